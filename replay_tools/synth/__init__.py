"""Synthetic subjects with ground truth: what the solver's accuracy tests stand on.

``make_case(name, seed=0, **overrides)`` builds a named take (``human``,
``human_occluded``, ``human_realskin``, ``sparse``, ``two_per_limb``, ``chain``,
``two_subjects``, ``still``) as a :class:`SynthTake`: the
:class:`~replay_tools.take.Take` a reader would return, plus the :class:`Truth` that
produced it. Modules: :mod:`.bodies` (segment trees and marker placements),
:mod:`.motion` (range of motion, forward kinematics), :mod:`.skin` (wobble, joint-line
blending, noise, occlusion), :mod:`.truth` (the truth and its files), :mod:`.cases` (the
named cases and the general :func:`generate`).
"""

from replay_tools.synth.bodies import (
    Body,
    JointSpec,
    MarkerSpec,
    SegmentSpec,
    chain_body,
    human_body,
)
from replay_tools.synth.cases import (
    CASES,
    OVERRIDES,
    LimbWindow,
    Settings,
    Subject,
    SynthError,
    case_names,
    generate,
    make_case,
    with_limb_occluded,
)
from replay_tools.synth.skin import OcclusionSettings, SkinSettings
from replay_tools.synth.truth import (
    SynthTake,
    Truth,
    TruthBone,
    load_truth,
    read_synth,
    truth_paths,
)

__all__ = [
    "CASES",
    "OVERRIDES",
    "Body",
    "JointSpec",
    "LimbWindow",
    "MarkerSpec",
    "OcclusionSettings",
    "SegmentSpec",
    "Settings",
    "SkinSettings",
    "Subject",
    "SynthError",
    "SynthTake",
    "Truth",
    "TruthBone",
    "case_names",
    "chain_body",
    "generate",
    "human_body",
    "load_truth",
    "make_case",
    "read_synth",
    "truth_paths",
    "with_limb_occluded",
]
