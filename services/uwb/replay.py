"""Recorded UWB data to replay through the multilateration: the LIAS-CUHKSZ planar two-way-ranging
dataset (8 anchors at one height, a trolley with 3 tags, motion-capture truth; MIT licence, see
tests/data/lias/SOURCE.md). Positions m, world frame of the dataset (z up); times s.

UWB file: no header; `YYYY-MM-DD H:MM:SS.fff`, then 24 ranges (m) ordered a0-t0, a0-t1, a0-t2, a1-t0,
...; blank or 0 is a dropout. Motion-capture file: header line, then time, x, y, z and 4 quaternion
components of the trolley's rigid body.
"""

from __future__ import annotations

import logging
import math
from datetime import datetime
from pathlib import Path

import numpy as np

from uwbquad.common.errors import ConfigError

log = logging.getLogger(__name__)

# From the dataset's README (m): anchors in the world frame, tags in the trolley's body frame.
LIAS_ANCHORS = np.array([
    [-3.4203, 3.0053, 1.0442], [0.0016, 3.0110, 1.0446], [3.6056, 2.9795, 1.0463], [3.6011, -0.0008, 1.0422],
    [3.5674, -3.0087, 1.0443], [-0.0072, -2.9652, 1.0444], [-3.4673, -2.9587, 1.0445], [-3.4858, -0.0098, 1.0457],
])
LIAS_TAG_OFFSETS = np.array([[-0.0689, -0.1423, 0.0011], [-0.0750, 0.1402, 0.0016], [0.2034, 0.1451, -0.0008]])
LIAS_N_ANCHORS, LIAS_N_TAGS = 8, 3
LIAS_ANCHORS.flags.writeable = False
LIAS_TAG_OFFSETS.flags.writeable = False

_EPOCH = datetime(1970, 1, 1)


def _seconds(stamp: str, where: str) -> float:
    """The dataset's local time stamp as seconds since 1970 (read as UTC: only differences matter)."""
    try:
        return (datetime.strptime(stamp.strip(), "%Y-%m-%d %H:%M:%S.%f") - _EPOCH).total_seconds()
    except ValueError:
        raise ConfigError(f"{where}: time stamp {stamp!r} is not 'YYYY-MM-DD H:MM:SS.fff'") from None


def load_lias_uwb(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(t (n,) s, ranges (n, 8 anchors, 3 tags) m with NaN for a dropout)."""
    p = Path(path)
    t: list[float] = []
    rows: list[list[float]] = []
    for lineno, line in enumerate(p.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        fields = line.split(",")
        where = f"{p}:{lineno}"
        if len(fields) != 1 + LIAS_N_ANCHORS * LIAS_N_TAGS:
            raise ConfigError(f"{where}: expected {1 + LIAS_N_ANCHORS * LIAS_N_TAGS} fields, got {len(fields)}")
        t.append(_seconds(fields[0], where))
        try:
            r = [float(f) if f.strip() else math.nan for f in fields[1:]]
        except ValueError:
            raise ConfigError(f"{where}: a range is not a number") from None
        rows.append([x if x > 0.0 else math.nan for x in r])  # 0 marks a dropout; NaN stays NaN
    if not rows:
        raise ConfigError(f"{p}: no UWB rows")
    return np.array(t), np.array(rows).reshape(-1, LIAS_N_ANCHORS, LIAS_N_TAGS)


def load_lias_mocap(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t (n,) s strictly increasing, body position (n, 3) m, quaternion (n, 4) in the file's order).
    Rows with a missing value, and rows whose time does not advance (the file repeats some), are
    left out."""
    p = Path(path)
    t: list[float] = []
    rows: list[list[float]] = []
    skipped = 0
    for lineno, line in enumerate(p.read_text().splitlines(), start=1):
        fields = line.split(",")
        if lineno == 1 and fields[0].strip() == "time":
            continue
        if len(fields) < 8 or not all(f.strip() for f in fields[:8]):
            skipped += 1
            continue
        where = f"{p}:{lineno}"
        stamp = _seconds(fields[0], where)
        if t and stamp <= t[-1]:
            skipped += 1
            continue
        try:
            rows.append([float(f) for f in fields[1:8]])
        except ValueError:
            raise ConfigError(f"{where}: a motion-capture value is not a number") from None
        t.append(stamp)
    if not rows:
        raise ConfigError(f"{p}: no motion-capture rows")
    if skipped:
        log.info("%s: left out %d incomplete or repeated rows", p, skipped)
    data = np.array(rows)
    return np.array(t), data[:, :3], data[:, 3:]


def lias_heading(quaternion: np.ndarray) -> np.ndarray:
    """Yaw (rad) of the trolley from the stored quaternions. Of the four stored components the 1st and
    4th stay near 0 and the 2nd and 3rd carry the rotation: read in the README's (w, x, y, z) order,
    the rigid body is a yaw psi composed with a half turn about x, q = (0, cos(psi/2), sin(psi/2), 0).
    The tag offsets of the README then fit as R_z(psi) applied to (x, y) unchanged (checked against the
    ranges in tests/unit/test_uwb_real_data.py)."""
    q = np.asarray(quaternion, dtype=float)
    return 2.0 * np.arctan2(q[:, 2], q[:, 1])


def lias_tag_positions(t: np.ndarray, mocap_t: np.ndarray, body: np.ndarray, heading: np.ndarray,
                       tag_offset: np.ndarray | None) -> np.ndarray:
    """Positions (m) of a tag at times t on the motion-capture clock: body position and heading
    interpolated linearly (heading through its cosine and sine), plus R_z(heading) tag_offset
    (None: the body origin itself)."""
    x = np.interp(t, mocap_t, body[:, 0])
    y = np.interp(t, mocap_t, body[:, 1])
    z = np.interp(t, mocap_t, body[:, 2])
    if tag_offset is None:
        return np.column_stack((x, y, z))
    h = np.arctan2(np.interp(t, mocap_t, np.sin(heading)), np.interp(t, mocap_t, np.cos(heading)))
    c, s = np.cos(h), np.sin(h)
    ox, oy, oz = np.asarray(tag_offset, dtype=float)
    return np.column_stack((x + c * ox - s * oy, y + s * ox + c * oy, z + oz))


def range_errors(ranges: np.ndarray, anchors: np.ndarray, tag_positions: np.ndarray) -> np.ndarray:
    """Measured minus true range (m), (n, anchors), NaN where a range is missing."""
    return ranges - np.linalg.norm(tag_positions[:, None, :] - anchors[None, :, :], axis=2)


def estimate_clock_offset(t_uwb: np.ndarray, ranges: np.ndarray, anchors: np.ndarray, mocap_t: np.ndarray,
                          body: np.ndarray, heading: np.ndarray, tag_offset: np.ndarray | None,
                          grid: np.ndarray) -> tuple[float, float]:
    """The offset d (s) with motion-capture time = UWB time + d that best explains the ranges of one
    tag, and its score: over `grid`, the median absolute range error after removing each link's median
    bias (robust to the dataset's per-link biases and outliers). Uses the ranges only, not a fix."""
    best = (math.inf, math.nan)
    for d in np.asarray(grid, dtype=float):
        e = range_errors(ranges, anchors, lias_tag_positions(t_uwb + d, mocap_t, body, heading, tag_offset))
        score = float(np.nanmedian(np.abs(e - np.nanmedian(e, axis=0))))
        if score < best[0]:
            best = (score, float(d))
    return best[1], best[0]
