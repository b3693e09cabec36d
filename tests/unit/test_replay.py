"""`uwbquad replay` (flight.replay, flight.rangelog): an MCAP recording re-run through the estimator
reproduces its estimates; another estimator gives another, scored run; the LIAS recording through
the range-log format is scored against motion capture; bad recordings are one line, partly broken
ones replay what is valid."""

from __future__ import annotations

import json
import re
from dataclasses import replace
from pathlib import Path
from typing import Any

import msgspec
import pytest

from tests.cli import run_cli
from uwbquad.common.config import StackConfig
from uwbquad.common.keys import Keys
from uwbquad.common.messages import SCHEMA_VERSION, Estimate, decode, encode
from uwbquad.common.vocabulary import EstimatorKind, UwbMode
from uwbquad.flight.mcap_io import McapRecorder, read_recording
from uwbquad.flight.rangelog import RecordingError, convert_lias, read_range_log
from uwbquad.flight.replay import replay
from uwbquad.flight.sim import simulate

LIAS = Path(__file__).resolve().parents[1] / "data" / "lias"


pytestmark = pytest.mark.usefixtures("keep_signal_handlers")


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("flight") / "flight.mcap"
    simulate(StackConfig(), 8.0, record=path)
    return path


@pytest.fixture(scope="module")
def lias_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return convert_lias(LIAS / "UWB_dynamic_exp_fast.csv", LIAS / "motion_capture_dynamic_exp_fast.csv",
                        tmp_path_factory.mktemp("lias") / "log")




def test_replay_with_the_recorded_estimator_reproduces_the_recorded_estimates(flight: Path) -> None:
    recorded = [decode(m.data, Estimate) for m in read_recording(flight).on("uwbquad/uav0/estimate")]
    result = replay(flight)
    assert result.estimator == StackConfig().estimator.kind
    assert len(result.estimates) == len(recorded) > 100
    for row, est in zip(result.estimates.tolist(), recorded, strict=True):
        assert row[0] == est.stamp
        assert row[1] == pytest.approx(est.state[6], abs=1e-12)
        assert row[2] == pytest.approx(est.state[8], abs=1e-12)
    vs = result.summary["vs_recorded"]
    assert vs["matched"] == len(recorded) and vs["max_abs_diff_m"] <= 1e-12
    assert result.summary["horizontal_error"]["n"] == len(recorded)


def test_replay_with_another_estimator_is_a_different_evaluated_run(flight: Path, tmp_path: Path,
                                                                    capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run_cli(["replay", str(flight), "--fast", "--estimator", "kf", "--out", str(tmp_path)], capsys)
    assert code == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["estimator"] == "kf" and summary["recorded_estimator"] == StackConfig().estimator.kind
    assert summary["vs_recorded"]["max_abs_diff_m"] > 0.01
    err = summary["horizontal_error"]
    assert err["n"] > 100 and 0 < err["median_m"] <= err["p95_m"] and err["rmse_m"] > 0
    assert f"RMSE {err['rmse_m']:.3f} m" in out
    for name in ("estimates.csv", "error.png", "trajectory.png"):
        assert (tmp_path / name).stat().st_size > 0
    header = (tmp_path / "estimates.csv").read_text().splitlines()[0]
    assert header.startswith("t [s],est_x [m],est_y [m]")


def _rewritten(src: Path, dst: Path, late: str, by: int, trigger: str) -> Path:
    """`src` with every message on `late` heard after the next `by` messages on `trigger` (log time
    theirs): a recorder that heard those payloads later than the estimator did."""
    rec = read_recording(src)
    wire = [m for m in rec.messages if m.encoding == "msgpack"]
    held: list[tuple[int, Any]] = []  # (triggers still to pass, message)
    out: list[tuple[str, bytes, int]] = []
    for m in wire:
        if m.channel == late:
            held.append((by, m))
            continue
        out.append((m.channel, m.data, m.log_time))
        if m.channel == trigger:
            held = [(k - 1, h) for k, h in held]
            out.extend((h.channel, h.data, m.log_time) for k, h in held if k == 0)
            held = [(k, h) for k, h in held if k > 0]
    out.extend((h.channel, h.data, wire[-1].log_time) for _, h in held)
    meta = {k: v for k, v in rec.metadata.items() if k not in ("schema_version", "root", "vehicle")}
    with McapRecorder(dst, Keys(), metadata=meta) as w:
        for key, data, t_ns in out:
            w.put(key, data, t_ns / 1e9)
    return dst


@pytest.mark.parametrize(("kind", "mode", "late", "trigger"), [
    ("mcc_kf", "twr", "uwbquad/uav0/imu", "uwbquad/uav0/uwb/fix"),
    ("mcc_kf", "twr", "uwbquad/uav0/cmd", "uwbquad/uav0/uwb/fix"),
    ("range_mcc", "twr", "uwbquad/uav0/imu", "uwbquad/uav0/uwb/ranges"),
    ("range_mcc", "tdoa", "uwbquad/uav0/imu", "uwbquad/uav0/uwb/tdoa"),
])
def test_inputs_the_recorder_heard_late_are_replayed_in_the_order_the_estimator_took_them(
        kind: str, mode: str, late: str, trigger: str, tmp_path: Path) -> None:
    cfg = StackConfig()
    cfg = replace(cfg, estimator=replace(cfg.estimator, kind=EstimatorKind(kind)),
                  uwb=replace(cfg.uwb, mode=UwbMode(mode)))
    simulate(cfg, 6.0, record=tmp_path / "flight.mcap")
    shuffled = _rewritten(tmp_path / "flight.mcap", tmp_path / "late.mcap", late, 2, trigger)
    result = replay(shuffled)
    vs = result.summary["vs_recorded"]
    assert result.summary["reordered_as_consumed"] > 50
    assert vs["matched"] == vs["recorded"] == vs["replayed"] > 100
    assert vs["max_abs_state_diff"] == 0.0


def test_one_forged_estimate_input_stamp_does_not_reorder_the_rest_of_the_replay(tmp_path: Path) -> None:
    # A recorded Estimate claiming an IMU sample from far in the future (imu_stamp 1e12 s) is one bound
    # against all the others: it is left out (its own fix loses its bound), and the late IMU samples of
    # every other fix are still put back where the estimator took them.
    cfg = StackConfig()
    simulate(replace(cfg, estimator=replace(cfg.estimator, kind=EstimatorKind.MCC_KF)), 6.0,
             record=tmp_path / "flight.mcap")
    late = _rewritten(tmp_path / "flight.mcap", tmp_path / "late.mcap", "uwbquad/uav0/imu", 2, "uwbquad/uav0/uwb/fix")
    honest = replay(late).summary
    rec = read_recording(late)
    est_key = "uwbquad/uav0/estimate"
    estimates = [i for i, m in enumerate(rec.messages) if m.channel == est_key]
    middle = estimates[len(estimates) // 2]
    forged = encode(msgspec.structs.replace(decode(rec.messages[middle].data, Estimate), imu_stamp=1e12))
    path = tmp_path / "forged.mcap"
    meta = {k: v for k, v in rec.metadata.items() if k not in ("schema_version", "root", "vehicle")}
    with McapRecorder(path, Keys(), metadata=meta) as w:
        for i, m in enumerate(rec.messages):
            if m.encoding == "msgpack":
                w.put(m.channel, forged if i == middle else m.data, m.log_time / 1e9)
    s = replay(path).summary
    assert honest["reordered_as_consumed"] - 2 <= s["reordered_as_consumed"] <= honest["reordered_as_consumed"]
    assert honest["reordered_as_consumed"] > 50 and s["vs_recorded"]["matched"] > 100
    assert s["vs_recorded"]["max_abs_diff_m"] < 1e-3


def test_estimates_the_recording_stopped_before_are_counted_apart(flight: Path, tmp_path: Path) -> None:
    # The recorder stopped before the live estimator answered its last inputs: the replay's answers to
    # them are no mismatch, and are counted.
    rec = read_recording(flight)
    est_key = "uwbquad/uav0/estimate"
    last = [i for i, m in enumerate(rec.messages) if m.channel == est_key][-3]
    path = tmp_path / "stopped.mcap"
    meta = {k: v for k, v in rec.metadata.items() if k not in ("schema_version", "root", "vehicle")}
    with McapRecorder(path, Keys(), metadata=meta) as w:
        for i, m in enumerate(rec.messages):
            if m.encoding == "msgpack" and not (m.channel == est_key and i >= last):
                w.put(m.channel, m.data, m.log_time / 1e9)
    vs = replay(path).summary["vs_recorded"]
    assert vs["replayed_after_the_recorded_end"] == 3
    assert vs["matched"] == vs["recorded"] == vs["replayed"] and vs["max_abs_state_diff"] == 0.0


def test_a_recording_of_another_message_schema_is_refused_in_one_line_naming_it(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "old.mcap"
    with McapRecorder(path, Keys(), metadata={"schema_version": "3"}):
        pass
    code, _, err = run_cli(["replay", str(path), "--fast", "--out", str(tmp_path / "out")], capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert f"{path}: recorded with message schema 3; this uwbquad reads schema {SCHEMA_VERSION} only" in err


# The LIAS recording (tests/data/lias: 60 s of the fast run, tag 0) through the range-log format, with this
# repository's estimators: range_mcc (the default) on the replay's range-log configuration
# (flight/replay.py RANGE_LOG_TUNING, 2D at the fix's altitude), the paper's at their default tuning (20 Hz
# epochs, 2.5D fixes); the per-epoch least-squares fix beside them. (RMSE, median, p95) m, measured; the
# pins allow 5 mm for changes of the estimators' numerics.
LIAS_PINNED = {"range_mcc": (0.082, 0.066, 0.128), "mcc_kf": (0.186, 0.158, 0.310), "kf": (0.201, 0.158, 0.312)}
LIAS_FIX = (0.201, 0.158, 0.312)


def _lias_numbers(text: str, what: str) -> tuple[float, float, float, int]:
    m = re.search(what + r": RMSE ([\d.]+) m, median ([\d.]+) m, p95 ([\d.]+) m over (\d+)", text)
    assert m is not None, text
    return float(m.group(1)), float(m.group(2)), float(m.group(3)), int(m.group(4))


@pytest.mark.parametrize("kind", sorted(LIAS_PINNED))
def test_replay_of_the_lias_range_log_prints_the_error_against_motion_capture(
        kind: str, lias_log: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # The stack's default estimator needs no --estimator.
    choose = [] if kind == StackConfig().estimator.kind else ["--estimator", kind]
    code, out, _ = run_cli(["replay", str(lias_log), "--fast", *choose, "--out", str(tmp_path)], capsys)
    assert code == 0
    rmse, median, p95, n = _lias_numbers(out, "against the recorded truth")
    assert (rmse, median, p95) == pytest.approx(LIAS_PINNED[kind], abs=0.005)
    assert n > 1000
    fix = _lias_numbers(out, "the per-epoch least-squares fix against the same truth")
    assert fix[:3] == pytest.approx(LIAS_FIX, abs=0.005) and fix[3] > 1000
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["fix_mode"] == "2.5d" and summary["failed_fixes"] == 0 and summary["skipped"] == {}
    assert summary["estimator"] == kind


def test_on_the_lias_recording_range_mcc_is_within_0_6_of_the_least_squares_fix(lias_log: Path) -> None:
    # The goal for the range estimator on real ranges; its bias states take up the links' +0.16 to
    # +0.31 m (without them it does worse than the fix: tests/unit/test_range_filter_real_data.py).
    s = replay(lias_log).summary
    assert s["estimator"] == "range_mcc"
    assert s["horizontal_error"]["rmse_m"] <= 0.6 * s["fix_error"]["rmse_m"]  # measured 0.41


def test_a_range_log_replayed_with_the_stacks_calibrated_bias_prior_cannot_start_range_mcc(lias_log: Path) -> None:
    # Why the range-log replay has its own tuning: with the stack's bias prior (0.02 m) the start's fix
    # check finds the LIAS fixes inconsistent with ranges that all read 0.16-0.31 m long.
    s = replay(lias_log, cfg=StackConfig()).summary
    assert s["estimator"] == "range_mcc" and s["estimates"] == 0 and s["fix_error"]["n"] > 1000
    assert s["no_estimate"].startswith(f"no estimate: range_mcc never started from the {s['fix_error']['n']} fixes")


def test_a_replay_that_gives_no_estimate_says_why_on_the_command_line(lias_log: Path, tmp_path: Path,
                                                                      capsys: pytest.CaptureFixture[str]) -> None:
    stack = tmp_path / "stack.json"
    stack.write_text("{}")  # the stack's own tuning: range_mcc cannot start on these uncalibrated ranges
    code, out, _ = run_cli(["replay", str(lias_log), "--fast", "--config", str(stack), "--out", str(tmp_path / "o")],
                        capsys)
    assert code == 0 and "uwbquad replay: 0 estimates with range_mcc" in out
    assert "uwbquad replay: no estimate: range_mcc never started from the" in out


def test_the_lias_converter_writes_the_documented_format(lias_log: Path) -> None:
    log = read_range_log(lias_log)
    assert sorted(log.anchors) == list(range(8))
    assert log.truth is not None and len(log.truth[0]) > 1000
    assert (log.r > 0).all() and len(log.t) > 9000
    assert (lias_log / "ranges.csv").read_text().splitlines()[2] == "stamp,anchor_id,range"


def _log(folder: Path, anchors: str | None, ranges: str | None, truth: str | None = None) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for name, text in (("anchors.csv", anchors), ("ranges.csv", ranges), ("truth.csv", truth)):
        if text is not None:
            (folder / name).write_text(text)
    return folder


ANCHORS = "id,x,y,z\n1,0,0,0\n2,10,0,0.5\n3,0,10,1.0\n4,10,10,2.5\n"


def _ranges(n: int = 40, extra: str = "") -> str:
    lines = ["stamp,anchor_id,range"]
    for k in range(n):
        for a, (x, y, z) in {1: (0, 0, 0), 2: (10, 0, 0.5), 3: (0, 10, 1.0), 4: (10, 10, 2.5)}.items():
            lines.append(f"{0.05 * k:.2f},{a},{((5 - x) ** 2 + (5 - y) ** 2 + (1 - z) ** 2) ** 0.5:.3f}")
        if k == 20 and extra:
            lines.append(extra)
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize(("files", "expected"), [
    ((None, _ranges()), "missing anchors file anchors.csv"),
    ((ANCHORS, None), "missing measurements file ranges.csv"),
    (("name,east,north\n1,0,0\n", _ranges()), "header must be 'id,x,y,z'"),
    ((ANCHORS, "stamp,anchor_id,range\n0.0,9,3.0\n0.1,9,3.0\n"), "no valid measurement; first skipped: "),
    ((ANCHORS, "time;anchor;range\n"), "unknown format"),
    ((ANCHORS, "stamp,anchor_id,range\n-100.0,1,3.0\n-99.9,2,3.0\n"),
     "ranges.csv: stamp -100 s is before 0 s: a range log's stamps must be >= 0 s"),
])
def test_a_bad_range_log_is_one_line_naming_the_file(files: tuple[str | None, str | None], expected: str,
                                                     tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    folder = _log(tmp_path / "log", *files)
    code, _, err = run_cli(["replay", str(folder), "--fast", "--out", str(tmp_path / "out")], capsys)
    assert code == 2
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert expected in err and str(folder) in err


def test_an_unknown_file_format_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "flight.bag"
    bad.write_bytes(b"#ROSBAG V2.0\n")
    code, _, err = run_cli(["replay", str(bad), "--fast", "--out", str(tmp_path / "out")], capsys)
    assert code == 2 and err.strip() == f"uwbquad replay: error: {bad}: unknown format (expected an MCAP " \
        "recording or a range-log folder with anchors.csv and ranges.csv or tdoa.csv, optional truth.csv)"


def test_an_mcap_file_of_another_program_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from mcap.writer import Writer

    path = tmp_path / "other.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        w.finish()
    code, _, err = run_cli(["replay", str(path), "--fast", "--out", str(tmp_path / "out")], capsys)
    assert code == 2 and "not a uwbquad recording" in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize(("extra", "reason"), [
    ("0.10,2,7.0", "stamp going backwards"),
    ("1.02,7,7.0", "anchor id not in anchors.csv"),
    ("1.02,3,seven", "unreadable line"),
])
def test_a_partly_broken_range_log_replays_what_is_valid_and_says_what_it_skipped(
        extra: str, reason: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    truth = "stamp,x,y,z\n0,5,5,1\n10,5,5,1\n"
    folder = _log(tmp_path / "log", ANCHORS, _ranges(extra=extra), truth)
    code, out, _ = run_cli(["replay", str(folder), "--fast", "--out", str(tmp_path / "out")], capsys)
    assert code == 0
    assert f"skipped 1 invalid entries: 1 {reason}" in out
    assert f"{folder / 'ranges.csv'}:86" in out  # the skipped line: after the header and 21 rounds of 4
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["measurements"] == 160 and summary["fix_mode"] == "3d"
    assert summary["horizontal_error"]["max_m"] < 0.01  # the ranges are exact: the fix is the truth


def test_a_cut_mcap_recording_replays_its_complete_chunks(flight: Path, tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    data = flight.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    code, out, _ = run_cli(["replay", str(cut), "--fast", "--out", str(tmp_path / "out")], capsys)
    assert code == 0
    assert "the recording is cut short" in out
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    whole = read_recording(flight).counts()["uwbquad/uav0/estimate"]
    assert 0 < summary["estimates"] < whole
    assert summary["vs_recorded"]["max_abs_diff_m"] <= 1e-12


def test_bad_payloads_in_a_recording_are_skipped_and_counted(tmp_path: Path) -> None:
    path = tmp_path / "r.mcap"
    good = read_recording_messages()
    with McapRecorder(path, Keys(), metadata={}) as rec:
        for key, payload, t in good:
            rec.put(key, payload, t)
        rec.put("uwbquad/uav0/uwb/fix", b"\xc1", good[-1][2])
    result = replay(path)
    assert result.skipped == {"uwb/fix/garbage": 1}
    assert result.summary["estimates"] > 0


def read_recording_messages() -> list[tuple[str, bytes, float]]:
    """A short flight's payloads, (key, payload, t)."""
    from uwbquad.common.bus.sim_bus import SimLoop
    from uwbquad.flight import sim

    got: list[tuple[str, bytes, float]] = []
    original = sim._fly

    def fly(cfg: StackConfig, seconds: float, keys: Keys, loop: SimLoop) -> Any:
        loop.tap(lambda k, p, t: got.append((k, p, t)))
        return original(cfg, seconds, keys, loop)

    sim._fly = fly
    try:
        sim.simulate(StackConfig(), 3.0)
    finally:
        sim._fly = original
    return got


def test_range_log_errors_are_recording_errors(tmp_path: Path) -> None:
    with pytest.raises(RecordingError, match="anchor id 1 given twice"):
        read_range_log(_log(tmp_path / "d", "id,x,y,z\n1,0,0,0\n1,1,1,1\n", _ranges()))


@pytest.mark.parametrize("which", ["mcap", "rangelog"])
def test_a_node_following_the_replay_hears_what_a_dashboard_shows(which: str, flight: Path, lias_log: Path) -> None:
    from uwbquad.common.keys import Topic
    from uwbquad.common.messages import AnchorLayout, RangeSet, TruthState

    heard: dict[str, int] = {}

    def observe(bus: Any, cfg: StackConfig) -> None:
        for topic, msg_type in ((Topic.TRUTH, TruthState), (Topic.ANCHORS, AnchorLayout), (Topic.RANGES, RangeSet),
                                (Topic.ESTIMATE, Estimate)):
            bus.subscribe(topic, msg_type, lambda m, t=topic: heard.__setitem__(t, heard.get(t, 0) + 1))

    result = replay(flight, observe=observe) if which == "mcap" else replay(lias_log, observe=observe)
    assert heard[Topic.ESTIMATE] == result.summary["estimates"]
    assert heard[Topic.TRUTH] > 100 and heard[Topic.RANGES] > 100 and heard[Topic.ANCHORS] >= 1
