"""``bonestream synth CASE --out FILE.c3d``: write a synthetic take and its ground truth.

The C3D is what any capture system would hand over (markers only, lab-style labels, gaps);
the truth goes beside it as ``FILE.truth.npz`` and ``FILE.truth.json`` so accuracy checks
and benchmarks can be run on files, the same path real data takes. Flags are in the units
people type (millimetres for noise and wobble); the generator works in metres.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from service.cli import CliError


def register(subparsers: Any) -> None:
    """Add the ``synth`` sub-command to the ``bonestream`` parser."""
    from replay_tools.synth import CASES

    cases = "\n".join(f"  {name:<15} {spec.description}" for name, spec in CASES.items())
    p = subparsers.add_parser(
        "synth",
        help="write a synthetic take (C3D) with its ground truth",
        description="Generate a synthetic motion-capture take with known skeleton and write "
        "it as a C3D plus FILE.truth.npz / FILE.truth.json beside it.",
        epilog=f"cases:\n{cases}",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("case", metavar="CASE", help="which synthetic case (listed below)")
    p.add_argument("--out", required=True, type=Path, metavar="FILE.c3d", help="C3D to write")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--duration", type=float, metavar="S", help="take length, seconds")
    p.add_argument("--rate", type=float, metavar="HZ", help="frame rate, Hz")
    p.add_argument("--noise", type=float, metavar="MM", help="white marker noise s.d., mm")
    p.add_argument("--wobble", type=float, metavar="MM", help="soft-tissue wobble RMS, mm")
    p.add_argument(
        "--occlusion", type=float, metavar="FRAC", help="target fraction of samples missing"
    )
    p.add_argument(
        "--with-joints",
        action="store_true",
        help="also store the true joint centres in the C3D as model points "
        "(POINT:MODELED; readers put them in extra_points, never among the markers)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from replay_tools.c3d import write_c3d
    from replay_tools.synth import SynthError, make_case

    out = Path(args.out)
    if out.suffix.lower() != ".c3d":
        raise CliError(f"--out must name a .c3d file, got {str(out)!r}")
    if not out.parent.is_dir():
        raise CliError(f"--out directory {str(out.parent)!r} does not exist; create it first")
    overrides: dict[str, float] = {}
    for flag, key, scale in (
        ("duration", "duration", 1.0),
        ("rate", "rate", 1.0),
        ("noise", "noise", 1e-3),
        ("wobble", "wobble", 1e-3),
        ("occlusion", "occlusion", 1.0),
    ):
        value = getattr(args, flag)
        if value is not None:
            overrides[key] = value * scale
    try:
        synth = make_case(args.case, seed=args.seed, **overrides)
    except SynthError as exc:
        raise CliError(str(exc)) from exc

    take, truth = synth.take, synth.truth
    extras = None
    if args.with_joints:
        extras = {name: truth.joint_centres[:, j] for j, name in enumerate(truth.joints)}
    try:
        write_c3d(out, take.markers, list(take.labels), take.rate, extra_points=extras)
    except ValueError as exc:
        raise CliError(f"cannot write {out}: {exc}") from exc
    npz, js = truth.save(out)
    s = truth.settings
    wobble = s["wobble"]
    wob = (
        f"{wobble[0] * 1e3:g}-{wobble[1] * 1e3:g} mm per marker"
        if isinstance(wobble, list)
        else f"{wobble * 1e3:g} mm"
    )
    print(
        f"Wrote {out}: synthetic case {args.case!r} (seed {s['seed']}), {take.n_frames} frames "
        f"at {take.rate:g} Hz ({take.n_frames / take.rate:.1f} s), {take.n_markers} markers "
        f"on {len(truth.segments)} segments joined by {len(truth.joints)} joints "
        f"(roots: {', '.join(truth.roots)}); noise {s['noise'] * 1e3:g} mm, wobble {wob}, "
        f"{s['occlusion'] * 100:.1f}% of marker samples occluded"
        f"{', joint centres stored as model points' if extras else ''}. Ground truth "
        f"(marker->segment, tree, joint centres, bone lengths, segment poses) in {npz.name} "
        f"and {js.name} beside it."
    )
    return 0
