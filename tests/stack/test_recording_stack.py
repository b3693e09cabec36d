"""`uwbquad up --record`: a flight of the whole stack on zenoh, recorded by its own `uwbquad record`
process, read back with the mcap reader, checked against the Foxglove schemas, and replayed."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

import jsonschema
import pytest

from tests.stack.conftest import unique_config
from tests.waiting import wait_for
from uwbquad.common.keys import Keys, Topic
from uwbquad.common.messages import ServiceHealth, decode
from uwbquad.flight.foxglove import FOXGLOVE_SCHEMAS, PROJECT_SCHEMAS
from uwbquad.flight.inprocess import free_tcp_port
from uwbquad.flight.mcap_io import WIRE_ENCODING, read_recording
from uwbquad.flight.replay import replay

pytestmark = pytest.mark.slow
# Estimates a recording holds before `up` is stopped: a replay with another estimator, which starts a
# few fixes later at its own validated fix, still has more than 100 (at exactly 100 it once had not).
RECORDED = 120


def _estimates_on_disk(path: Path, channels: tuple[str, ...]) -> int:
    """The fewest estimates on any of the view `channels` of the recording at `path` so far."""
    if not path.exists() or path.stat().st_size < 8:
        return 0
    rec = read_recording(path)
    return min(sum(1 for _ in rec.on(c)) for c in channels)


def _up_recorded(tmp_path: Path, config: dict[str, object], extra: list[str], channels: tuple[str, ...]) -> Path:
    """`up --record` with `config` and `extra` arguments, stopped by SIGINT once every one of the view
    `channels` holds RECORDED estimates; the recording's path."""
    config_file = tmp_path / "stack.json"
    config_file.write_text(json.dumps(config))
    path = tmp_path / "flight.mcap"
    log_file = tmp_path / "up.log"
    err = log_file.open("wb")
    up = subprocess.Popen([sys.executable, "-m", "uwbquad.app.cli", "--log-level", "WARNING", "up", "--record",
                           str(path), *extra, "--no-dashboard", "--config", str(config_file),
                           "--listen", f"tcp/127.0.0.1:{free_tcp_port()}"],
                          stdout=subprocess.DEVNULL, stderr=err)
    try:
        wait_for(lambda: _estimates_on_disk(path, channels) >= RECORDED, 120,
                 f"{RECORDED} estimates recorded on {channels}")
        up.send_signal(signal.SIGINT)
        assert up.wait(timeout=60) == 130, log_file.read_text()[-3000:]
    finally:
        if up.poll() is None:
            up.kill()
            up.wait()
        err.close()
    return path


@pytest.mark.parametrize("kind", ["mcc_kf", "range_mcc"])
def test_up_record_writes_every_channel_and_the_replay_reproduces_its_estimates(kind: str, tmp_path: Path) -> None:
    cfg = unique_config()
    path = _up_recorded(tmp_path, {"root": cfg.root, "estimator": {"kind": kind}}, [], ("/estimate",))
    rec = read_recording(path)
    assert rec.cut is None  # closed cleanly, with its summary
    keys = Keys(cfg.root, cfg.vehicle)
    counts = rec.counts()
    for topic in (Topic.TRUTH, Topic.IMU, Topic.RANGES, Topic.FIX, Topic.ANCHORS, Topic.ESTIMATE, Topic.CMD):
        assert counts[keys.key(topic)] > 0, topic
    for service in ("plant", "uwb", "estimator", "controller"):
        assert counts[keys.key(Topic.HEALTH, service)] > 0
    # Against the bus traffic: between its first and last recorded health message, each service published
    # (its own counter) exactly as many messages as the recording holds on its keys (the recorder may join
    # a moment after the services start, so the count starts at a health message).
    own = {"plant": (Topic.TRUTH, Topic.IMU), "uwb": (Topic.RANGES, Topic.FIX, Topic.ANCHORS),
           "estimator": (Topic.ESTIMATE, Topic.ANCHOR_HEALTH), "controller": (Topic.CMD,)}
    for service, topics in own.items():
        health_key = keys.key(Topic.HEALTH, service)
        mine = {keys.key(t) for t in topics} | {health_key}
        seen, marks = 0, []
        for m in rec.messages:
            if m.channel in mine:
                if m.channel == health_key:
                    marks.append((decode(m.data, ServiceHealth).published, seen))
                seen += 1
        assert len(marks) >= 3, service
        (first_published, first_seen), (last_published, last_seen) = marks[0], marks[-1]
        assert last_seen - first_seen == last_published - first_published, service
    # The views are one per wire message (truth and estimate give a pose each and a transform each).
    assert counts["/pose/true"] == counts[keys.key(Topic.TRUTH)]
    assert counts["/pose/estimate"] == counts[keys.key(Topic.ESTIMATE)]
    assert counts["/tf"] == counts[keys.key(Topic.TRUTH)] + counts[keys.key(Topic.ESTIMATE)]
    assert counts["/uwb/fix"] == counts[keys.key(Topic.FIX)]
    assert set(rec.schemas) == set(FOXGLOVE_SCHEMAS) | set(PROJECT_SCHEMAS)
    validators = {n: jsonschema.Draft202012Validator(json.loads(d)) for n, (_, d) in rec.schemas.items()}
    for m in rec.messages:
        if m.encoding != WIRE_ENCODING:
            validators[m.schema].validate(json.loads(m.data))

    same = replay(path)
    vs = same.summary["vs_recorded"]
    # Estimate for estimate, to rounding: the replay gives each IMU sample and command on the side of each
    # fix or range set the live estimator took it on (the stamps every estimate carries).
    assert vs["matched"] == vs["recorded"] == vs["replayed"] == counts[keys.key(Topic.ESTIMATE)], vs
    assert vs["max_abs_state_diff"] <= 1e-9, vs
    other = replay(path, estimator="kf")
    assert other.summary["vs_recorded"]["max_abs_diff_m"] > vs["max_abs_diff_m"]
    assert other.summary["horizontal_error"]["n"] > 100


def test_up_record_of_a_fleet_records_each_vehicle_and_a_replay_of_one_reproduces_its_estimates(
        tmp_path: Path) -> None:
    cfg = unique_config()
    path = _up_recorded(tmp_path, {"root": cfg.root}, ["--vehicles", "2"], ("/uav0/estimate", "/uav1/estimate"))
    rec = read_recording(path)
    assert rec.cut is None
    assert json.loads(rec.metadata["vehicles"]) == ["uav0", "uav1"]
    counts = rec.counts()
    for v in ("uav0", "uav1"):
        keys = Keys(cfg.root, v)
        for topic in (Topic.TRUTH, Topic.IMU, Topic.FIX, Topic.ESTIMATE, Topic.CMD):
            assert counts[keys.key(topic)] > 0, (v, topic)
        assert counts[f"/{v}/pose/true"] == counts[keys.key(Topic.TRUTH)]
        assert counts[f"/{v}/pose/estimate"] == counts[keys.key(Topic.ESTIMATE)]
        assert counts[f"/{v}/tf"] == counts[keys.key(Topic.TRUTH)] + counts[keys.key(Topic.ESTIMATE)]
    vs = replay(path, vehicle="uav1").summary["vs_recorded"]
    assert vs["matched"] == vs["recorded"] == vs["replayed"] == counts[Keys(cfg.root, "uav1").key(Topic.ESTIMATE)], vs
    assert vs["max_abs_state_diff"] <= 1e-9, vs
