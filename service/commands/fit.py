"""``bonestream fit RECORDING --out skeleton.json [--report report.json]``."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from service.commands.files import check_output, say_notes
from service.commands.progress import ProgressBar
from solver.calibrate import FitReport, FitSettings, fit_with_report
from solver.errors import SolverError
from solver.humanoid import NotHumanoidError, map_humanoid
from solver.rigid_skeleton import joint_too_few_markers
from solver.skeleton import Skeleton

SHORT_TAKE_S = 10.0  # the human range of motion agreed from 12 s prefixes on
LARGEST_PERSON_M = 3.2
"""A tree whose markers span more than this at rest is no person: 2.1 m with the arms
up is 2.8 m. The input check refuses only spans of 50 "metres" and more, so a take in
feet stored as metres (a 1.75 m performer spans 5.7) fits, bigger than life, and this
is the place to say so. A crane or a vehicle is as big: a warning, not a refusal."""


def size_warnings(skel: Skeleton) -> list[str]:
    """A warning per tree (performer) whose markers span more than
    :data:`LARGEST_PERSON_M` at rest: the file's unit is the likelier cause."""
    P = skel.rest_marker_positions
    tree = skel.tree_index[skel.marker_body_index]
    out = []
    for k in np.unique(tree):  # a loop over trees (performers)
        pts = P[tree == k]
        span = float(np.linalg.norm(pts[:, None] - pts[None], axis=2).max())
        if span > LARGEST_PERSON_M:
            root = skel.roots[int(k)]
            out.append(
                f"warning: the tree of {root} spans {span:.1f} m at rest, taller than any "
                "person: if it is one, the file's unit is wrong (feet stored as metres "
                "span 3.3 times a person)"
            )
    return out


def summary(skel: Skeleton, report: FitReport) -> str:
    """A short human summary: bodies, tree, bone lengths, joints not well determined."""
    lines = [
        f"{len(skel.bodies)} bodies, {len(skel.joints)} joints, "
        f"{len(skel.marker_labels)} markers, {len(skel.roots)} tree(s); "
        f"fitted in {sum(report.stage_seconds.values()):.2f} s",
    ]
    seconds = report.n_frames / report.rate if report.rate > 0 else 0.0
    if seconds < SHORT_TAKE_S:
        lines.append(
            f"warning: only {seconds:.1f} s of motion; a calibration wants {SHORT_TAKE_S:g}-60 s "
            "moving every joint through its range (bodies and tree from a short take may be "
            "wrong)"
        )
    lines += size_warnings(skel)
    role = humanoid_roles(skel)
    for b in skel.bodies:
        parent = b.parent or "(root)"
        name = f"{b.name} {role[b.name]}" if b.name in role else b.name
        lines.append(f"  {name:<19} <- {parent:<7} markers: {' '.join(b.markers)}")
    if skel.bones:
        lines.append("bones (m), from joint to joint:")
        for bone in skel.bones:
            name = f"{bone.body} {role[bone.body]}" if bone.body in role else bone.body
            lines.append(f"  {name:<19} {bone.start} -> {bone.end}  {bone.length:.3f}")
    # (a joint whose hinge slide was undone is not identifiable: its reason says so)
    weak = [j for j in skel.joints if not j.identifiable or j.coverage < 0.5 or j.hinge_axis]
    reasons = {e["name"]: e.get("why_not_identifiable", "") for e in report.joints}
    for j in weak:
        why = []
        if not j.identifiable:
            why.append(
                "not identifiable: "
                + (
                    reasons.get(j.name)
                    or joint_too_few_markers(skel, j)
                    or "the joint barely moved"
                )
            )
        elif j.coverage < 0.5:
            why.append(f"motion coverage only {j.coverage:.0%}")
        if j.name in report.refinement.get("hinges_slid_m", {}):
            why.append(
                "moved as a hinge: its centre along the axis, which no motion fixes, is set "
                "midway between its neighbouring joints"
            )
        elif j.hinge_axis is not None:
            why.append("moved as a hinge: centre fixed only up to a slide along its axis")
        lines.append(f"  joint {j.name}: " + "; ".join(why))
    if report.unused_markers:
        lines.append("markers set aside: " + _grouped(report.unused_markers))
    if report.smoothed_s > 0:
        lines.append(
            f"camera noise {report.white_noise_m * 1e3:.1f} mm (typical marker, per axis): "
            f"tracks low-passed ({report.smoothed_s * 1e3:.0f} ms Gaussian) before fitting"
        )
    if report.excursions:
        lines.append(
            "samples removed as label swaps or ghosts (a marker jumping away and back): "
            + ", ".join(f"{k} ({v})" for k, v in report.excursions.items())
        )
    if report.reassigned:
        lines.append(
            "moved to a neighbouring body on a second look (joint-line / soft-tissue "
            "markers): " + ", ".join(m["marker"] for m in report.reassigned)
        )
    if report.cut_edges:
        lines.append(f"spanning-tree edges cut as implausible: {report.cut_edges}")
    jointed = {b for j in skel.joints for b in (j.parent, j.child)}
    alone = [b for b in skel.bodies if b.name not in jointed]
    if alone and len(skel.bodies) > 1:
        # a tree of one body: a floor or prop marker, or a segment no joint tied in
        lines.append(
            "bodies joined to nothing (a reference or prop marker, or a segment whose joint "
            "the take did not show): "
            + ", ".join(f"{b.name} ({' '.join(b.markers)})" for b in alone)
        )
    return "\n".join(lines)


def humanoid_roles(skel: Skeleton) -> dict[str, str]:
    """Body name -> humanoid role (``LeftUpperLeg``...; solver.humanoid), or nothing for a
    skeleton that is not a humanoid's: a person reads a summary by segments, not ``b7``."""
    try:
        return {body: role for role, body in map_humanoid(skel).roles.items()}
    except NotHumanoidError:
        return {}
    except Exception:  # an annotation of the summary: never the reason a fit fails
        return {}


def _grouped(why_of: dict[str, str], show: int = 6) -> str:
    """``label (why)`` for a few; a reason shared by many labels (hundreds of unlabelled
    fragments in a raw export) once, with a count and the first labels."""
    by_why: dict[str, list[str]] = {}
    for label, why in why_of.items():
        by_why.setdefault(why, []).append(label)
    parts: list[str] = []
    for why, labels in by_why.items():
        if len(labels) <= show:
            parts.extend(f"{lab} ({why})" for lab in labels)
        else:
            parts.append(f"{len(labels)} markers ({why}): {' '.join(labels[:show])} ...")
    return ", ".join(parts)


def _distinct(outputs: dict[str, Path]) -> None:
    """Refuse two outputs on one file: ``--report X --out X`` had written the report over
    the skeleton and said "skeleton written"."""
    from service.cli import CliError

    seen: dict[Path, str] = {}
    for flag, path in outputs.items():
        key = path.resolve()
        if key in seen:
            raise CliError(f"{seen[key]} and {flag} are the same file ({path}): give each its own")
        seen[key] = flag


def run(args: argparse.Namespace) -> int:
    from replay_tools.take import load_take

    out = check_output(args.out, (".json",), "--out")
    outputs = {"--out": out}
    if args.report:
        outputs["--report"] = check_output(args.report, (".json",), "--report")
    if getattr(args, "solve", None):
        outputs["--solve"] = check_output(args.solve, (".npz", ".csv"), "--solve")
    _distinct(outputs)
    take = load_take(args.recording)
    bar = ProgressBar()
    bar.stage("reading", 0.0)
    settings = FitSettings(
        use_unlabelled=bool(getattr(args, "use_unlabelled", False)),
        keep_noisy=bool(getattr(args, "keep_noisy", False)),
    )
    try:
        skel, report = fit_with_report(
            take.markers, take.rate, take.labels, settings=settings, progress=bar.stage
        )
    except SolverError as exc:
        # what the reader noted (units inferred, a rate the header disagrees with, gaps)
        # is often the reason; and the message names the take it is about
        if take.notes:
            print(f"read {args.recording}:", file=sys.stderr)
            say_notes(take.notes, lambda line: print(line, file=sys.stderr))
        raise SolverError(f"{args.recording}: {exc}") from exc
    skel.save(out)
    doc: dict[str, Any] = report.to_dict()
    doc["source"] = str(args.recording)
    doc["reader_notes"] = list(take.notes)
    if skel.rest_frame is not None and 0 <= skel.rest_frame < take.n_frames:
        # the skeleton's rest_pose.frame is a row of the take; this is the take's number
        doc["rest_capture_frame"] = int(take.frames[skel.rest_frame])
    doc["humanoid_roles"] = humanoid_roles(skel)  # body -> role; {} when not a humanoid
    if args.report:
        Path(args.report).write_text(json.dumps(doc, indent=1), encoding="utf-8")
    if take.notes:  # what the reader inferred or fixed (units, gaps, model outputs...)
        print(f"read {args.recording}:")
        say_notes(take.notes, print)
    print(summary(skel, report))
    print(f"skeleton written to {out}")
    if getattr(args, "solve", None):
        from service.commands.solve import solve_to_file

        solve_to_file(take, skel, Path(args.solve))
        print(f"poses written to {args.solve}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "fit",
        help="fit a skeleton to a recording (C3D, TRC or .mcap)",
        description="Estimate bodies, tree, joints and bone lengths from marker "
        "trajectories alone, and write the skeleton JSON.",
    )
    p.add_argument("recording", help="input take: .c3d, .trc or .mcap")
    p.add_argument("--out", required=True, help="skeleton JSON to write")
    p.add_argument("--report", help="also write a JSON report (stage times, residuals)")
    p.add_argument("--solve", metavar="POSES", help="also solve poses into this .npz/.csv")
    p.add_argument(
        "--use-unlabelled",
        action="store_true",
        help="also fit unlabelled trajectories (Vicon's *N); by default they are set aside, "
        "as their numbers do not follow one marker",
    )
    p.add_argument(
        "--keep-noisy",
        action="store_true",
        help="also fit markers far noisier than the rest (by default a marker with 3.5x "
        "the take's frame-to-frame noise, and 2 mm more, is set aside and named)",
    )
    p.set_defaults(func=run)
