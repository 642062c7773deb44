"""Writing and reading solved poses: ``.npz`` (arrays, lossless) and ``.csv`` (one row per frame).

The npz holds one array per :class:`~solver.pose.Poses` field, names as string arrays, and
a few scalars that say how to read it: ``format`` (``bonestream.poses``), ``version``,
``axes`` and ``units`` (the preset the numbers are in, see :mod:`solver.axes`),
``quaternion_order`` (``xyzw``), ``flag_names``/``flag_bits`` (the per-body flag bits) and
``info`` (JSON: skeleton id and version, source file, settings). Shapes: ``T`` frames, ``B``
bodies, ``J`` joints, ``R`` roots, ``M`` markers::

    frame (T,) int64            time (T,) float64 s
    body_positions (T, B, 3)    body_rotations (T, B, 4) xyzw world
    local_rotations (T, B, 4)   joint_positions (T, J, 3)
    root_positions (T, R, 3)    err (T, B) RMS residual, NaN where no marker was used
    flags (T, B) uint8          rejected (T, M) bool     n_used (T,)   iterations (T,)

The CSV is for spreadsheets and quick plots: ``frame, time``, then per body ``{body}.x .y .z
.qx .qy .qz .qw`` (world), ``{body}.lqx .lqy .lqz .lqw`` (local), ``{body}.err
{body}.flags``, then per joint ``{joint}.x .y .z``; empty cells are NaN (not solved).
Both are written atomically (temporary file, then rename).
"""

from __future__ import annotations

import csv
import io
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from replay_tools.atomic import atomic_write_bytes
from replay_tools.errors import ReaderError
from solver.pose import FLAG_NAMES, Poses

FORMAT = "bonestream.poses"
VERSION = 1

_ARRAYS = (
    "frame",
    "time",
    "body_positions",
    "body_rotations",
    "local_rotations",
    "joint_positions",
    "root_positions",
    "err",
    "flags",
    "rejected",
    "n_used",
    "iterations",
)
_NAMES = ("body_names", "joint_names", "root_names", "marker_labels")


def save_poses(
    path: str | os.PathLike[str], poses: Poses, info: dict[str, Any] | None = None
) -> Path:
    """Write ``poses`` to ``path`` (``.npz`` or ``.csv`` by extension); returns the path."""
    p = Path(path)
    ext = p.suffix.lower()
    if ext == ".npz":
        buf = io.BytesIO()
        meta = dict(poses.info)
        meta.update(info or {})
        payload: dict[str, Any] = {
            "format": np.array(FORMAT),
            "version": np.array(VERSION),
            "axes": np.array(poses.axes),
            "units": np.array(poses.units),
            "quaternion_order": np.array("xyzw"),
            "flag_names": np.array(list(FLAG_NAMES)),
            "flag_bits": np.array(list(FLAG_NAMES.values()), np.uint8),
            "info": np.array(json.dumps(meta, default=str)),
        }
        payload.update({k: np.array(getattr(poses, k), dtype=str).reshape(-1) for k in _NAMES})
        payload.update({k: np.asarray(getattr(poses, k)) for k in _ARRAYS})
        np.savez_compressed(buf, **payload)
        atomic_write_bytes(p, buf.getvalue())
    elif ext == ".csv":
        atomic_write_bytes(p, _csv_text(poses).encode("utf-8"))
    else:
        raise ReaderError(f"{p}: cannot write poses as {ext!r}; use .npz or .csv")
    return p


def load_poses(path: str | os.PathLike[str]) -> Poses:
    """Read a poses ``.npz`` written by :func:`save_poses`.

    Raises :class:`ReaderError` for a missing file, another format or a newer version.
    """
    p = Path(path)
    try:
        with np.load(p, allow_pickle=False) as z:
            if "format" not in z or str(z["format"]) != FORMAT:
                raise ReaderError(f"{p}: not a bonestream poses file")
            if int(z["version"]) > VERSION:
                raise ReaderError(
                    f"{p}: poses file version {int(z['version'])} is newer than this "
                    f"bonestream reads ({VERSION}); update bonestream"
                )
            arrays = {k: z[k] for k in _ARRAYS}
            names = {k: tuple(str(s) for s in z[k]) for k in _NAMES}
            axes, units = str(z["axes"]), str(z["units"])
            info = json.loads(str(z["info"]))
    except (OSError, ValueError, KeyError) as exc:
        if "pickled" in str(exc):  # numpy's own advice (load it unsafely) is not ours
            raise ReaderError(
                f"{p}: not a bonestream poses file: not an .npz archive of arrays (numpy "
                "would have to unpickle it, which a poses file never needs: not loaded)"
            ) from exc
        raise ReaderError(f"{p}: cannot read poses: {exc}") from exc
    return Poses(**names, **arrays, axes=axes, units=units, info=info)  # type: ignore[arg-type]


def _csv_text(poses: Poses) -> str:
    head = ["frame", "time"]
    for b in poses.body_names:
        head += [f"{b}.{c}" for c in ("x", "y", "z", "qx", "qy", "qz", "qw")]
        head += [f"{b}.{c}" for c in ("lqx", "lqy", "lqz", "lqw", "err", "flags")]
    for j in poses.joint_names:
        head += [f"{j}.{c}" for c in ("x", "y", "z")]
    T = poses.err.shape[0]
    per_body = np.concatenate(
        [
            poses.body_positions,
            poses.body_rotations,
            poses.local_rotations,
            poses.err[..., None],
            poses.flags[..., None].astype(np.float64),
        ],
        axis=-1,
    ).reshape(T, -1)
    cols = np.concatenate(
        [
            poses.frame[:, None].astype(np.float64),
            poses.time[:, None],
            per_body,
            poses.joint_positions.reshape(T, -1),
        ],
        axis=1,
    )
    out = io.StringIO()
    csv.writer(out, lineterminator="\n").writerow(head)
    if T:
        body = io.StringIO()
        np.savetxt(body, cols, fmt="%.9g", delimiter=",")
        text = body.getvalue()
        # NaN (not solved) as empty cells, which spreadsheets and pandas read as missing
        text = text.replace("nan,", ",").replace(",nan\n", ",\n")
        out.write(text)
    return out.getvalue()
