"""TDoA rows in the range log (flight/rangelog.py, tdoa.csv) and their replay (flight/tdoa_replay.py):
parsed with the range rows' one-line errors, and replayed through range_mcc with a pinned error on a
small synthetic log with truth."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from uwbquad.app.cli import main
from uwbquad.common.config import StackConfig, UwbConfig
from uwbquad.flight.rangelog import RecordingError, read_range_log, write_range_log
from uwbquad.flight.replay import replay

ANCHORS = {a.id: a.position for a in UwbConfig().anchors}


def _truth(t: np.ndarray) -> np.ndarray:
    """A slow 0.3 m circle in 20 s around (3, 3) m at 1 m altitude."""
    w = 2.0 * math.pi / 20.0
    return np.column_stack([3.0 + 0.3 * np.sin(w * t), 3.0 + 0.3 * np.cos(w * t), np.ones_like(t)])


def synthetic_tdoa_log(folder: Path, seconds: float = 20.0, noise: float = 0.05, seed: int = 0,
                       nlos: tuple[int, float] | None = None) -> Path:
    """Consecutive-pair TDoA at 120 Hz (six anchors in turn, each at 20 Hz), Gaussian noise `noise` m on
    each difference; nlos (anchor, bias m): that anchor reads long by bias from half the log on."""
    rng = np.random.default_rng(seed)
    ids = list(ANCHORS)
    pos = np.array([ANCHORS[a] for a in ids])
    t = np.arange(1, int(seconds * 120)) / 120.0
    p = _truth(t)
    j = np.arange(1, len(t) + 1) % len(ids)
    i = (j - 1) % len(ids)
    d = np.linalg.norm(p[:, None, :] - pos[None, :, :], axis=2)
    rows = np.arange(len(t))
    diff = d[rows, j] - d[rows, i] + rng.normal(0.0, noise, len(t))
    if nlos is not None:
        late = t > seconds / 2
        diff += np.where(late & (j == nlos[0]), nlos[1], 0.0) - np.where(late & (i == nlos[0]), nlos[1], 0.0)
    tt = np.arange(0.0, seconds + 0.01, 0.01)
    return write_range_log(folder, ANCHORS, np.zeros(0), np.zeros(0, dtype=int), np.zeros(0), (tt, _truth(tt)),
                           "synthetic TDoA", tdoa=(t, np.array(ids)[i], np.array(ids)[j], diff))


def test_tdoa_rows_are_read_back_as_written(tmp_path: Path) -> None:
    folder = synthetic_tdoa_log(tmp_path / "log", seconds=2.0)
    rl = read_range_log(folder)
    assert not (folder / "ranges.csv").exists() and len(rl.t) == 0
    assert len(rl.tdoa_t) == 239 and rl.n_skipped == 0
    assert (rl.tdoa_i[0], rl.tdoa_j[0]) == (0, 1) and (rl.tdoa_i[5], rl.tdoa_j[5]) == (5, 0)


@pytest.mark.parametrize(("line", "reason"), [
    ("0.5,1,2", "unreadable line (expected stamp s, anchor_i, anchor_j, difference m)"),
    ("0.5,1,x,0.2", "unreadable line (expected stamp s, anchor_i, anchor_j, difference m)"),
    ("0.5,1,9,0.2", "anchor id not in anchors.csv"),
    ("0.5,2,2,0.0", "anchor_i equals anchor_j"),
    ("0.001,1,2,0.2", "stamp going backwards"),
])
def test_a_bad_tdoa_row_is_skipped_and_counted_with_its_line(line: str, reason: str, tmp_path: Path) -> None:
    folder = synthetic_tdoa_log(tmp_path / "log", seconds=1.0)
    path = folder / "tdoa.csv"
    lines = path.read_text().splitlines()
    lines.insert(60, line)  # after the header comment, the header and 58 rows (0.483 s)
    path.write_text("\n".join(lines) + "\n")
    rl = read_range_log(folder)
    assert rl.skipped == {reason: 1}
    assert rl.first_skip.startswith(f"{path}:61")


def test_a_tdoa_file_with_another_header_or_no_rows_is_one_error(tmp_path: Path) -> None:
    folder = synthetic_tdoa_log(tmp_path / "log", seconds=1.0)
    (folder / "tdoa.csv").write_text("stamp,a,b,d\n0,1,2,0.1\n")
    with pytest.raises(RecordingError, match=r"tdoa\.csv:1: header must be 'stamp,anchor_i,anchor_j,difference'"):
        read_range_log(folder)
    (folder / "tdoa.csv").write_text("stamp,anchor_i,anchor_j,difference\n0,1,1,0.1\n")
    with pytest.raises(RecordingError, match=r"tdoa\.csv: no valid measurement; first skipped: .*anchor_i equals"):
        read_range_log(folder)


def test_replaying_a_synthetic_tdoa_log_runs_range_mcc_within_its_pinned_error(tmp_path: Path) -> None:
    """The log is calibrated (no link biases), so it is replayed with the stack's configuration (bias
    prior 0.02 m; measured 0.020 m RMSE, seeds 0-1). Without one, the replay's tuning for real,
    uncalibrated radios (bias prior 0.3 m) gives 0.069 to 0.076 m: biases that loose are weakly
    observable from differences alone (the fix's MCC-KF: 0.027 to 0.029 m)."""
    folder = synthetic_tdoa_log(tmp_path / "log")
    s = replay(folder, cfg=StackConfig()).summary
    assert s["estimator"] == "range_mcc" and s["fix"] == "tdoa" and s["tdoa_measurements"] == 2399
    err = s["horizontal_error"]
    assert err["n"] > 350  # 20 Hz estimates from the first validated fix on
    assert err["rmse_m"] < 0.025
    assert replay(folder).summary["horizontal_error"]["rmse_m"] < 0.1


def test_replaying_a_tdoa_log_with_one_anchor_nlos_keeps_range_mcc_near_the_truth(tmp_path: Path) -> None:
    clean = replay(synthetic_tdoa_log(tmp_path / "a"), cfg=StackConfig()).summary["horizontal_error"]
    nlos = replay(synthetic_tdoa_log(tmp_path / "b", nlos=(2, 0.6)), cfg=StackConfig()).summary
    assert nlos["horizontal_error"]["rmse_m"] < 0.03 and nlos["horizontal_error"]["rmse_m"] < 1.3 * clean["rmse_m"]
    fix = replay(synthetic_tdoa_log(tmp_path / "c", nlos=(2, 0.6)), estimator="mcc_kf").summary
    assert fix["horizontal_error"]["rmse_m"] > 3 * nlos["horizontal_error"]["rmse_m"]  # the fix cannot tell


def test_cli_replays_a_tdoa_log_and_writes_its_summary(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    folder = synthetic_tdoa_log(tmp_path / "log", seconds=5.0)
    assert main(["replay", str(folder), "--fast", "--out", str(tmp_path / "out")]) == 0
    out = capsys.readouterr().out
    assert "estimates with range_mcc" in out and "RMSE" in out
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["fix"] == "tdoa" and summary["failed_fixes"] <= 1  # the first epoch holds one row


def test_a_recorded_tdoa_flight_replays_estimate_for_estimate(tmp_path: Path) -> None:
    from dataclasses import replace

    from uwbquad.common.vocabulary import UwbMode
    from uwbquad.flight.mcap_io import read_recording
    from uwbquad.flight.sim import simulate

    cfg = StackConfig()
    cfg = replace(cfg, uwb=replace(cfg.uwb, mode=UwbMode.TDOA))
    path = tmp_path / "tdoa.mcap"
    simulate(cfg, 8.0, record=path)
    assert read_recording(path).counts()["uwbquad/uav0/uwb/tdoa"] > 900  # 120 Hz
    vs = replay(path).summary["vs_recorded"]
    assert vs["matched"] == vs["recorded"] > 100 and vs["max_abs_diff_m"] <= 1e-12


def test_a_gap_in_the_stamps_costs_no_epochs(tmp_path: Path) -> None:
    # One row 10^4 s after the others: only the non-empty epochs are kept (a row at 1e9 s once asked
    # for 2e10 of them), and the replay still runs the rows before it.
    from uwbquad.flight.replay import _epochs
    from uwbquad.flight.tdoa_replay import tdoa_epochs

    folder = synthetic_tdoa_log(tmp_path / "log", seconds=2.0)
    path = folder / "tdoa.csv"
    path.write_text(path.read_text() + "10000.0,1,2,0.5\n")
    (folder / "ranges.csv").write_text("stamp,anchor_id,range\n0.5,1,3.0\n0.52,2,3.0\n10000.0,3,3.0\n")
    rl = read_range_log(folder)
    stamps, epochs = tdoa_epochs(rl, 0.05, 0.0)
    assert len(stamps) == len(epochs) == 41 and all(epochs) and stamps[-1] == pytest.approx(10000.0)
    r_stamps, _, valid = _epochs(rl, 0.05)
    assert len(r_stamps) == 3 and valid.any(axis=1).all() and r_stamps[-1] == pytest.approx(10000.0)
    assert replay(folder).summary["estimates"] > 20


def test_a_tdoa_log_that_never_starts_says_why(tmp_path: Path) -> None:
    # One anchor pair gives no TDoA fix, so range_mcc never starts: the summary says so in one line.
    folder = synthetic_tdoa_log(tmp_path / "log", seconds=2.0)
    path = folder / "tdoa.csv"
    lines = path.read_text().splitlines()
    head = [ln for ln in lines if not ln[:1].isdigit()]
    path.write_text("\n".join(head + [ln for ln in lines if ln.split(",")[1:3] == ["1", "2"]]) + "\n")
    s = replay(folder).summary
    assert s["estimates"] == 0 and s["failed_fixes"] == s["epochs"] > 0
    assert s["no_estimate"] == (f"no estimate: none of the {s['epochs']} epochs gave a TDoA fix (a 3d TDoA fix "
                                "needs 5 anchors in one UWB period), so range_mcc never started")


def test_a_tdoa_row_before_0_s_is_one_error_naming_the_file(tmp_path: Path) -> None:
    folder = synthetic_tdoa_log(tmp_path / "log", seconds=1.0)
    path = folder / "tdoa.csv"
    lines = path.read_text().splitlines()
    lines.insert(next(i for i, ln in enumerate(lines) if ln[:1].isdigit()), "-100.0,1,2,0.5")
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(RecordingError, match=f"^{path}: stamp -100 s is before 0 s"):
        replay(folder)
