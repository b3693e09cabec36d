"""The range log: a simple, documented format for UWB ranges from anywhere (docs/RECORDINGS.md).

A range log is a folder of CSV files, each with a header line; lines starting with '#' are comments:
- anchors.csv: `id,x,y,z`: anchor id (integer), position m (world frame, z up);
- ranges.csv: `stamp,anchor_id,range`: time s (one clock, never going backwards), anchor id, range m;
- tdoa.csv: `stamp,anchor_i,anchor_j,difference`: time s (the same clock, never going backwards), two
  different anchor ids, and the time difference of arrival as a distance d_j - d_i m (the tag's
  distance to anchor_j minus its distance to anchor_i); a log holds ranges.csv, tdoa.csv or both;
- truth.csv (optional): `stamp,x,y,z`: the tag's true position m at time s, on the ranges' clock.

Reading is forgiving of single bad lines and strict about the file as a whole: a line that cannot be
read, names an anchor not in anchors.csv (a TDoA row: also one naming one anchor twice) or whose stamp
goes backwards is skipped and counted
(`RangeLog.skipped`, reason -> count, with the first such line in `first_skip`); a missing or empty
anchors file, a file of another format, or a log with no valid measurement is a RecordingError naming
the file and what is wrong.

`convert_lias` writes the LIAS-CUHKSZ planar recording (services.uwb.replay) in this format: one tag's
ranges, and the motion capture moved onto the UWB clock as that tag's true position.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from uwbquad.common.errors import ConfigError

ANCHORS, RANGES, TRUTH, TDOA = "anchors.csv", "ranges.csv", "truth.csv", "tdoa.csv"
HEADERS = {ANCHORS: ("id", "x", "y", "z"), RANGES: ("stamp", "anchor_id", "range"), TRUTH: ("stamp", "x", "y", "z"),
           TDOA: ("stamp", "anchor_i", "anchor_j", "difference")}


class RecordingError(ConfigError):
    """A recording that cannot be replayed: the message names the file and what is wrong."""


@dataclass
class RangeLog:
    """A read range log. anchors: id -> position (m); t (n,) s, anchor (n,) ids, r (n,) m in file order;
    truth: (t (k,) s, position (k, 3) m) or None; skipped: reason -> lines skipped. TDoA rows (tdoa.csv;
    empty without it): tdoa_t (p,) s, tdoa_i and tdoa_j (p,) anchor ids, tdoa_d (p,) m = d_j - d_i."""

    folder: Path
    anchors: dict[int, tuple[float, float, float]]
    t: np.ndarray
    anchor: np.ndarray
    r: np.ndarray
    truth: tuple[np.ndarray, np.ndarray] | None
    skipped: dict[str, int] = field(default_factory=dict)
    first_skip: str = ""
    tdoa_t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    tdoa_i: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    tdoa_j: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    tdoa_d: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def n_skipped(self) -> int:
        return sum(self.skipped.values())


def is_range_log(path: Path) -> bool:
    return path.is_dir() and any((path / f).exists() for f in (RANGES, ANCHORS, TDOA))


def _rows(path: Path) -> list[tuple[int, list[str]]]:
    """(line number, fields) of each data line of a CSV with the expected header."""
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise RecordingError(f"{path}: not a text file (unknown format)") from None
    header_seen = False
    out: list[tuple[int, list[str]]] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        fields = [f.strip() for f in s.split(",")]
        if not header_seen:
            want = HEADERS[path.name]
            if tuple(f.lower() for f in fields) != want:
                raise RecordingError(f"{path}:{lineno}: header must be {','.join(want)!r}, got {s!r} (unknown format)")
            header_seen = True
            continue
        out.append((lineno, fields))
    if not header_seen:
        raise RecordingError(f"{path}: empty (expected the header {','.join(HEADERS[path.name])!r})")
    return out


def _floats(fields: list[str], n: int) -> list[float] | None:
    if len(fields) != n:
        return None
    try:
        values = [float(f) for f in fields]
    except ValueError:
        return None
    return values if all(math.isfinite(v) for v in values) else None


def read_anchors(path: Path) -> dict[int, tuple[float, float, float]]:
    if not path.exists():
        raise RecordingError(f"{path.parent}: missing anchors file {path.name} (id,x,y,z in m)")
    anchors: dict[int, tuple[float, float, float]] = {}
    for lineno, fields in _rows(path):
        v = _floats(fields, 4)
        if v is None or v[0] != int(v[0]):
            raise RecordingError(f"{path}:{lineno}: expected id,x,y,z (integer id, positions in m), "
                                 f"got {','.join(fields)!r}")
        aid = int(v[0])
        if aid in anchors:
            raise RecordingError(f"{path}:{lineno}: anchor id {aid} given twice")
        anchors[aid] = (v[1], v[2], v[3])
    if not anchors:
        raise RecordingError(f"{path}: no anchors")
    return anchors


def read_range_log(folder: str | Path) -> RangeLog:
    """Read the range log in `folder` (module docstring)."""
    root = Path(folder)
    if not root.is_dir():
        raise RecordingError(f"{root}: not a range-log folder (expected {ANCHORS}, {RANGES} and optionally {TRUTH})")
    anchors = read_anchors(root / ANCHORS)
    ranges_path = root / RANGES
    tdoa_path = root / TDOA
    if not ranges_path.exists() and not tdoa_path.exists():
        raise RecordingError(f"{root}: missing measurements file {RANGES} (stamp s, anchor_id, range m) "
                             f"or {TDOA} (stamp s, anchor_i, anchor_j, difference m)")
    skipped: dict[str, int] = {}
    first: list[str] = []

    def skip(reason: str, where: str) -> None:
        skipped[reason] = skipped.get(reason, 0) + 1
        if not first:
            first.append(f"{where}: {reason}")

    t: list[float] = []
    ids: list[int] = []
    r: list[float] = []
    for lineno, fields in _rows(ranges_path) if ranges_path.exists() else []:
        where = f"{ranges_path}:{lineno}"
        v = _floats(fields, 3)
        if v is None or v[1] != int(v[1]) or v[2] < 0:
            skip("unreadable line (expected stamp s, anchor_id, range m >= 0)", where)
            continue
        aid = int(v[1])
        if aid not in anchors:
            skip(f"anchor id not in {ANCHORS}", where + f" (anchor {aid})")
            continue
        if t and v[0] < t[-1]:
            skip("stamp going backwards", where + f" ({v[0]:.6f} s after {t[-1]:.6f} s)")
            continue
        t.append(v[0])
        ids.append(aid)
        r.append(v[2])
    td = _read_tdoa(tdoa_path, anchors, skip) if tdoa_path.exists() else ([], [], [], [])
    if not t and not td[0]:
        detail = f"; first skipped: {first[0]}" if first else ""
        source = ranges_path if ranges_path.exists() else tdoa_path
        raise RecordingError(f"{source}: no valid measurement{detail}")
    truth = _read_truth(root / TRUTH, skip) if (root / TRUTH).exists() else None
    return RangeLog(root, anchors, np.array(t), np.array(ids, dtype=int), np.array(r), truth, skipped,
                    first[0] if first else "", np.array(td[0], dtype=float), np.array(td[1], dtype=int),
                    np.array(td[2], dtype=int), np.array(td[3], dtype=float))


def _read_tdoa(path: Path, anchors: dict[int, tuple[float, float, float]], skip: Callable[[str, str], None]
               ) -> tuple[list[float], list[int], list[int], list[float]]:
    """The TDoA rows of tdoa.csv as (stamps s, anchor_i, anchor_j, differences m), bad lines skipped
    with the reasons of the range rows."""
    t: list[float] = []
    ai: list[int] = []
    aj: list[int] = []
    d: list[float] = []
    for lineno, fields in _rows(path):
        where = f"{path}:{lineno}"
        v = _floats(fields, 4)
        if v is None or v[1] != int(v[1]) or v[2] != int(v[2]):
            skip("unreadable line (expected stamp s, anchor_i, anchor_j, difference m)", where)
            continue
        i, j = int(v[1]), int(v[2])
        missing = [a for a in (i, j) if a not in anchors]
        if missing:
            skip(f"anchor id not in {ANCHORS}", where + f" (anchor {missing[0]})")
            continue
        if i == j:
            skip("anchor_i equals anchor_j", where + f" (anchor {i})")
            continue
        if t and v[0] < t[-1]:
            skip("stamp going backwards", where + f" ({v[0]:.6f} s after {t[-1]:.6f} s)")
            continue
        t.append(v[0])
        ai.append(i)
        aj.append(j)
        d.append(v[3])
    return t, ai, aj, d


def _read_truth(path: Path, skip: object) -> tuple[np.ndarray, np.ndarray]:
    t: list[float] = []
    p: list[list[float]] = []
    for lineno, fields in _rows(path):
        where = f"{path}:{lineno}"
        v = _floats(fields, 4)
        if v is None:
            skip("unreadable truth line (expected stamp s, x, y, z m)", where)  # type: ignore[operator]
            continue
        if t and v[0] <= t[-1]:
            skip("truth stamp not increasing", where)  # type: ignore[operator]
            continue
        t.append(v[0])
        p.append(v[1:])
    if len(t) < 2:
        raise RecordingError(f"{path}: fewer than 2 valid truth rows")
    return np.array(t), np.array(p)


def write_range_log(folder: str | Path, anchors: dict[int, tuple[float, float, float]], t: np.ndarray,
                    anchor: np.ndarray, r: np.ndarray, truth: tuple[np.ndarray, np.ndarray] | None = None,
                    comment: str = "", tdoa: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None
                    ) -> Path:
    """Write a range log (module docstring) into `folder` (created); returns the folder. ranges.csv is
    written when `t` holds rows or no `tdoa` (stamps s, anchor_i, anchor_j, differences m) is given."""
    root = Path(folder)
    root.mkdir(parents=True, exist_ok=True)
    head = "".join(f"# {line}\n" for line in comment.splitlines())
    (root / ANCHORS).write_text(head + "id,x,y,z\n" + "".join(
        f"{a},{p[0]:.4f},{p[1]:.4f},{p[2]:.4f}\n" for a, p in anchors.items()))
    if len(t) or tdoa is None:
        (root / RANGES).write_text(head + "stamp,anchor_id,range\n" + "".join(
            f"{ti:.3f},{a},{ri:.3f}\n" for ti, a, ri in zip(t.tolist(), anchor.tolist(), r.tolist(), strict=True)))
    if tdoa is not None:
        (root / TDOA).write_text(head + "stamp,anchor_i,anchor_j,difference\n" + "".join(
            f"{ti:.4f},{i},{j},{di:.4f}\n" for ti, i, j, di in zip(*(x.tolist() for x in tdoa), strict=True)))
    if truth is not None:
        tt, pp = truth
        (root / TRUTH).write_text(head + "stamp,x,y,z\n" + "".join(
            f"{ti:.4f},{p[0]:.4f},{p[1]:.4f},{p[2]:.4f}\n" for ti, p in zip(tt.tolist(), pp.tolist(), strict=True)))
    return root


def convert_lias(uwb_csv: str | Path, mocap_csv: str | Path, out: str | Path, *, tag: int = 0) -> Path:
    """The LIAS-CUHKSZ planar run (UWB_dynamic_exp_*.csv, motion_capture_dynamic_exp_*.csv) as a range log
    of tag `tag` (0, 1 or 2): anchor ids 0-7 at the dataset's positions, stamps s since the first UWB row,
    dropouts left out; truth: the tag's position (body position plus the rotated tag offset) at each
    motion-capture row, moved onto the UWB clock by the offset estimated from the ranges
    (services.uwb.replay.estimate_clock_offset)."""
    from uwbquad.services.uwb.replay import (
        LIAS_ANCHORS,
        LIAS_N_TAGS,
        LIAS_TAG_OFFSETS,
        estimate_clock_offset,
        lias_heading,
        lias_tag_positions,
        load_lias_mocap,
        load_lias_uwb,
    )

    if tag not in range(LIAS_N_TAGS):
        raise ConfigError(f"LIAS tag must be 0 to {LIAS_N_TAGS - 1}, got {tag}")
    t_uwb, ranges = load_lias_uwb(uwb_csv)
    t_mc, body, quat = load_lias_mocap(mocap_csv)
    heading = lias_heading(quat)
    rr = ranges[:, :, tag]
    offset, _ = estimate_clock_offset(t_uwb, rr, LIAS_ANCHORS, t_mc, body, heading, LIAS_TAG_OFFSETS[tag],
                                      np.arange(-0.5, 0.5, 0.01))
    t0 = float(t_uwb[0])
    k, a = np.nonzero(~np.isnan(rr))  # row-major: by row, then anchor
    truth_t = t_mc - offset - t0
    truth_p = lias_tag_positions(t_mc, t_mc, body, heading, LIAS_TAG_OFFSETS[tag])
    anchors = {i: (float(p[0]), float(p[1]), float(p[2])) for i, p in enumerate(LIAS_ANCHORS)}
    comment = (f"LIAS-CUHKSZ planar two-way ranging, tag {tag}, from {Path(uwb_csv).name} and {Path(mocap_csv).name};\n"
               f"stamps: s since the first UWB row; truth moved onto the UWB clock by {offset:+.2f} s")
    return write_range_log(out, anchors, t_uwb[k] - t0, a, rr[k, a], (truth_t, truth_p), comment)
