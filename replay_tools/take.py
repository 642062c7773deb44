"""A take: marker trajectories in the array convention plus what came with them.

Every reader returns a :class:`Take` already converted to the convention: ``markers`` is
``float64 (n_frames, n_markers, 3)`` in metres, native frame (right-handed, Z up), NaN where
a marker was not seen. Whatever the reader had to fix on the way (units, gaps stored as
zeros, duplicated trajectories, model outputs set aside) is listed in ``notes`` so a user
can see it.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from replay_tools.errors import ReaderError


@dataclass(frozen=True, eq=False)
class Take:
    """Marker trajectories of one take.

    Attributes
    ----------
    markers : (T, M, 3) float64, metres, NaN where not seen.
    labels : M marker labels, as in the source file.
    rate : nominal frame rate, Hz.
    frames : (T,) int64 capture frame numbers as the source counts them: a TRC's ``Frame#``
        column (usually from 1); for a C3D, from 0 as ezc3d counts them (the header's first
        frame, which C3D counts from 1, minus one), so Nexus frame 261 is frame 260 here.
    times : (T,) float64 seconds on the source clock (a TRC's ``Time`` column, a recording's
        source times); ``(frames - frames[0]) / rate``, from 0, when the file has none (C3D).
    extra_points : model outputs found among the points (joint centres, segment points),
        label -> (T, 3) metres, NaN where absent. Never mixed into ``markers``.
    notes : what the reader changed or set aside, one line each.
    source : where the take came from (a path or a description).
    t_src_ns : (T,) int64 source times in nanoseconds where the source gave them so (a
        recording's ``t_src``), else None. ``times`` holds them as float64 seconds, which
        round a clock of epoch nanoseconds to a few hundred nanoseconds: replay and
        ``convert`` send these instead, exact (an outside audit saw every recorded
        ``t_src`` come back changed by up to 123 ns).
    """

    markers: NDArray[np.float64]
    labels: tuple[str, ...]
    rate: float
    frames: NDArray[np.int64]
    times: NDArray[np.float64]
    extra_points: Mapping[str, NDArray[np.float64]] = field(default_factory=dict)
    notes: tuple[str, ...] = ()
    source: str = ""
    t_src_ns: NDArray[np.int64] | None = None

    def __post_init__(self) -> None:
        m = self.markers
        if m.ndim != 3 or m.shape[2] != 3:
            raise ReaderError(f"{self.source}: markers must be (T, M, 3), got {m.shape}")
        if m.shape[1] != len(self.labels):
            raise ReaderError(
                f"{self.source}: {m.shape[1]} marker columns but {len(self.labels)} labels"
            )
        if self.frames.shape != (m.shape[0],) or self.times.shape != (m.shape[0],):
            raise ReaderError(f"{self.source}: frames/times must have one entry per frame")
        if self.t_src_ns is not None and self.t_src_ns.shape != (m.shape[0],):
            raise ReaderError(f"{self.source}: t_src_ns must have one entry per frame")
        if not (np.isfinite(self.rate) and self.rate > 0):
            raise ReaderError(f"{self.source}: frame rate must be positive, got {self.rate}")

    @property
    def n_frames(self) -> int:
        return int(self.markers.shape[0])

    @property
    def n_markers(self) -> int:
        return int(self.markers.shape[1])

    def slice(self, start: int = 0, stop: int | None = None) -> Take:
        """Frames ``[start, stop)`` as a new take (arrays are views)."""
        sl = slice(start, stop)
        return Take(
            markers=self.markers[sl],
            labels=self.labels,
            rate=self.rate,
            frames=self.frames[sl],
            times=self.times[sl],
            extra_points={k: v[sl] for k, v in self.extra_points.items()},
            notes=self.notes,
            source=self.source,
            t_src_ns=None if self.t_src_ns is None else self.t_src_ns[sl],
        )

    def source_ns(self) -> NDArray[np.int64]:
        """(T,) source times in integer nanoseconds: ``t_src_ns`` where the take has them,
        else ``times`` rounded."""
        if self.t_src_ns is not None:
            return self.t_src_ns
        return np.round(self.times * 1e9).astype(np.int64)


def load_take(path: str | os.PathLike[str]) -> Take:
    """Read a C3D, TRC or bonestream recording (``.mcap``) by its extension."""
    p = Path(path)
    if not p.exists():
        raise ReaderError(f"{p}: no such file")
    if p.is_dir():
        raise ReaderError(f"{p}: a directory, not a take (give a .c3d, .trc or .mcap file)")
    ext = p.suffix.lower()
    if ext == ".c3d":
        from replay_tools.c3d import read_c3d

        return read_c3d(p)
    if ext == ".trc":
        from replay_tools.trc import read_trc

        return read_trc(p)
    if ext == ".mcap":
        from replay_tools.recording import read_take

        return read_take(p)
    raise ReaderError(f"{p}: unknown file type {ext!r}; expected .c3d, .trc or .mcap")
