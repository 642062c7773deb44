"""A C3D writer at the byte level, for the files ezc3d cannot write: integer data, DEC and
MIPS processors, analog samples in the frames, parameters missing, empty or stored as
another type, header frame words that saturate or wrap. Written for an outside audit of
the reader (2026-12-25) without the project's code, and checked there against an
independent reader (py-c3d 0.6.0): it stays independent of :mod:`replay_tools.c3d_raw`.

``write(path, xyz, labels, rate, ...)``: ``xyz`` (T, M, 3) in file units, NaN for gaps.
"""

from __future__ import annotations

import struct

import numpy as np

BLOCK = 512


def _e(proc):
    return ">" if proc == 86 else "<"


def enc_float(x, proc):
    if proc == 86:
        return struct.pack(">f", x)
    if proc == 85:
        b = struct.pack("<f", x * 4.0) if x != 0 else b"\0\0\0\0"
        return b[2:4] + b[0:2]
    return struct.pack("<f", x)


def enc_floats(arr, proc):
    a = np.asarray(arr, dtype=np.float64).ravel()
    if proc == 86:
        return a.astype(">f4").tobytes()
    if proc == 85:
        f = (a * 4.0).astype("<f4")
        h = f.view("<u2").reshape(-1, 2)[:, ::-1].copy()
        return h.tobytes()
    return a.astype("<f4").tobytes()


class P:
    """A parameter: type -1 char, 1 byte, 2 int16, 4 float."""

    def __init__(self, name, kind, value, dims=None, desc=b""):
        self.name, self.kind, self.value, self.dims, self.desc = name, kind, value, dims, desc


def char_param(name, strings, width=None, pad=b" ", desc=b""):
    if isinstance(strings, (str, bytes)):
        s = strings.encode("latin-1") if isinstance(strings, str) else strings
        return P(name, -1, s, dims=[len(s)], desc=desc)
    bs = [s.encode("utf-8") if isinstance(s, str) else s for s in strings]
    w = width or max([len(b) for b in bs] + [1])
    data = b"".join(b[:w].ljust(w, pad) for b in bs)
    return P(name, -1, data, dims=[w, len(bs)], desc=desc)


def int_param(name, values, dims=None):
    v = np.atleast_1d(np.asarray(values, dtype=np.int64))
    if dims is None:
        dims = [] if v.size == 1 and np.ndim(values) == 0 else [v.size]
    return P(name, 2, v, dims=dims)


def float_param(name, values, dims=None):
    v = np.atleast_1d(np.asarray(values, dtype=np.float64))
    if dims is None:
        dims = [] if v.size == 1 and np.ndim(values) == 0 else [v.size]
    return P(name, 4, v, dims=dims)


def _param_bytes(groups, proc):
    e = _e(proc)
    out = bytearray()
    recs = []
    for gid, (gname, params) in enumerate(groups.items(), start=1):
        nm = gname.encode()
        rec = bytes([len(nm), (256 - gid) & 0xFF]) + nm
        recs.append([rec, b"\0"])  # desc: length 0
        for p in params:
            nm = p.name.encode()
            head = bytes([len(nm), gid]) + nm
            body = struct.pack("b", p.kind) + bytes([len(p.dims)]) + bytes(p.dims)
            if p.kind == -1:
                body += p.value
            elif p.kind == 1:
                body += bytes(np.asarray(p.value, dtype=np.uint8))
            elif p.kind == 2:
                vals = np.asarray(p.value) & 0xFFFF
                body += vals.astype(e + "u2").tobytes()
            else:
                body += enc_floats(p.value, proc)
            body += bytes([len(p.desc)]) + p.desc
            recs.append([head, body])
    for i, (head, body) in enumerate(recs):
        last = i == len(recs) - 1
        off = 0 if last else 2 + len(body)
        out += head + struct.pack(e + "h", off) + body
    return bytes(out)


def write(
    path,
    xyz,
    labels,
    rate,
    *,
    proc=84,
    integer=False,
    scale=None,
    units="mm",
    y_screen="+Z",
    x_screen="+X",
    residual=None,  # (T,M) float residuals; negative = invalid; None -> from NaN
    # how NaN gaps are stored: "neg" (0,0,0 and residual -1), "zero" (0,0,0, residual 0),
    # "nan" (NaN coordinates, residual 0; float only)
    gap_style="neg",
    first_frame=1,
    header_first=None,
    header_last=None,
    n_analog=0,
    analog_per_frame=1,
    analog=None,  # (T*analog_per_frame, n_analog) raw stored values
    analog_rate=None,
    point_frames="int",  # "int", "float", None, or ("raw", value)
    trial=None,  # (start, end) 1-based 32-bit
    trial_kind=2,
    long_frames=None,
    descriptions=True,
    label_width=None,
    label_pad=b" ",
    labels_split=255,
    extra_point_params=(),
    extra_groups=None,
    header_rate=None,
    param_start_block=2,
    drop=(),
    empty=(),  # (group, name, kind): a parameter stored with no value at all
):
    xyz = np.asarray(xyz, dtype=np.float64)
    T, M, _ = xyz.shape
    e = _e(proc)
    if scale is None:
        scale = 0.1 if integer else -1.0
    if not integer:
        scale = -abs(scale)
    gap = np.isnan(xyz).any(axis=2)
    if residual is None:
        residual = np.where(gap, -1.0, 0.0)
    # --- parameters ---
    point = [int_param("USED", M)]
    if point_frames == "int":
        point.append(int_param("FRAMES", T & 0xFFFF if T <= 65535 else 65535))
    elif point_frames == "float":
        point.append(float_param("FRAMES", float(T)))
    elif isinstance(point_frames, tuple):
        kind, v = point_frames
        point.append(int_param("FRAMES", v) if kind == "int" else float_param("FRAMES", v))
    if long_frames is not None:
        point.append(float_param("LONG_FRAMES", float(long_frames)))
    point.append(float_param("SCALE", scale))
    point.append(float_param("RATE", rate))
    point.append(int_param("DATA_START", 0))  # patched below
    labs = list(labels)
    chunks = [labs[i : i + labels_split] for i in range(0, len(labs), labels_split)] or [[]]
    for k, ch in enumerate(chunks):
        nm = "LABELS" if k == 0 else f"LABELS{k + 1}"
        point.append(char_param(nm, ch, width=label_width, pad=label_pad))
        if descriptions:
            point.append(
                char_param(
                    "DESCRIPTIONS" if k == 0 else f"DESCRIPTIONS{k + 1}",
                    [""] * len(ch),
                    width=label_width or 1,
                )
            )
    if units is not None:
        point.append(char_param("UNITS", units))
    if x_screen is not None:
        point.append(char_param("X_SCREEN", x_screen))
    if y_screen is not None:
        point.append(char_param("Y_SCREEN", y_screen))
    point += list(extra_point_params)
    groups = {"POINT": point}
    an = [int_param("USED", n_analog)]
    if n_analog:
        an += [
            char_param("LABELS", [f"A{i}" for i in range(n_analog)]),
            char_param("DESCRIPTIONS", [""] * n_analog, width=1),
            float_param("GEN_SCALE", 1.0),
            float_param("SCALE", [1.0] * n_analog),
            int_param("OFFSET", [0] * n_analog),
            char_param("UNITS", ["V"] * n_analog),
        ]
    an.append(float_param("RATE", analog_rate if analog_rate else rate * analog_per_frame))
    groups["ANALOG"] = an
    if trial is not None:
        s, t = trial
        if trial_kind == 2:
            groups["TRIAL"] = [
                int_param("ACTUAL_START_FIELD", [s & 0xFFFF, s >> 16]),
                int_param("ACTUAL_END_FIELD", [t & 0xFFFF, t >> 16]),
            ]
        else:
            groups["TRIAL"] = [
                float_param("ACTUAL_START_FIELD", [s]),
                float_param("ACTUAL_END_FIELD", [t]),
            ]
    if extra_groups:
        groups.update(extra_groups)
    for g, n in drop:
        if n is None:
            groups.pop(g, None)
        else:
            groups[g] = [p for p in groups[g] if p.name != n]
    for g, n, kind in empty:
        groups[g] = [p for p in groups[g] if p.name != n]
        groups[g].append(P(n, kind, np.zeros(0, dtype=np.int64 if kind == 2 else float), dims=[0]))
    pb = _param_bytes(groups, proc)
    n_pblocks = (4 + len(pb) + BLOCK - 1) // BLOCK
    data_start = param_start_block + n_pblocks
    # patch DATA_START
    for p in groups.get("POINT", []):
        if p.name == "DATA_START":
            p.value = np.array([data_start])
    pb = _param_bytes(groups, proc)
    psec = bytes([1, 0x50, n_pblocks, proc]) + pb
    psec = psec.ljust(n_pblocks * BLOCK, b"\0")
    # --- header ---
    hf = first_frame if header_first is None else header_first
    hl = (first_frame + T - 1) if header_last is None else header_last
    hf, hl = min(hf, 65535), min(hl, 65535)
    h = bytearray(BLOCK)
    h[0] = param_start_block
    h[1] = 0x50
    struct.pack_into(e + "HHHHH", h, 2, M, n_analog * analog_per_frame, hf, hl, 10)
    h[12:16] = enc_float(scale, proc)
    struct.pack_into(e + "HH", h, 16, data_start, analog_per_frame)
    h[20:24] = enc_float(header_rate if header_rate is not None else rate, proc)
    # --- data ---
    res = np.where(residual < 0, -1.0, residual)
    if integer:
        q = np.where(gap[..., None], 0.0, xyz / scale)
        coords = np.rint(q).astype(np.int64)
        if np.abs(coords).max() > 32767:
            raise ValueError(f"int16 overflow: {np.abs(coords).max()}")
        rw = np.where(res < 0, -1, np.clip(np.rint(res / abs(scale)), 0, 255)).astype(np.int64)
        if gap_style == "zero":
            rw = np.where(gap, 0, rw)
        words = np.concatenate([coords, rw[..., None]], axis=2).reshape(T, 4 * M)
        if n_analog:
            a = np.asarray(analog).reshape(T, analog_per_frame * n_analog)
            words = np.concatenate([words, np.rint(a).astype(np.int64)], axis=1)
        data = (words & 0xFFFF).astype(e + "u2").tobytes()
    else:
        if gap_style == "nan":
            q = xyz.copy()
            rw = np.where(res < 0, 0.0, np.rint(res / abs(scale)))
        else:
            q = np.where(gap[..., None], 0.0, xyz)
            rw = np.where(res < 0, -1.0, np.rint(res / abs(scale)))
            if gap_style == "zero":
                rw = np.where(gap, 0.0, rw)
        words = np.concatenate([q, rw[..., None]], axis=2).reshape(T, 4 * M)
        if n_analog:
            a = np.asarray(analog, dtype=np.float64).reshape(T, analog_per_frame * n_analog)
            words = np.concatenate([words, a], axis=1)
        data = enc_floats(words, proc)
    pad = (-len(data)) % BLOCK
    with open(path, "wb") as f:
        f.write(bytes(h))
        f.write(b"\0" * (BLOCK * (param_start_block - 2)))
        f.write(psec)
        f.write(data)
        f.write(b"\0" * pad)
    return data_start
