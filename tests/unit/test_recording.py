"""Recording a flight to MCAP (flight.mcap_io, flight.foxglove): every payload kept as it was, the
Foxglove channels valid against their schemas, the flight unchanged by being recorded, the file
closed on Ctrl-C and readable after kill -9."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader

from tests.waiting import wait_for
from uwbquad.common.config import StackConfig
from uwbquad.common.keys import Keys, Topic
from uwbquad.common.messages import SCHEMA_VERSION
from uwbquad.flight import sim
from uwbquad.flight.foxglove import FOXGLOVE_SCHEMAS, PROJECT_SCHEMAS
from uwbquad.flight.mcap_io import WIRE_ENCODING, McapRecorder, read_recording, topic_of

SECONDS = 6.0


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """One recorded flight, with the payloads the loop carried counted by a second tap of its own."""
    path = tmp_path_factory.mktemp("rec") / "flight.mcap"
    cfg = StackConfig()
    traffic: dict[str, int] = {}
    payloads: dict[str, list[bytes]] = {}
    original = sim._fly

    def fly(cfg: StackConfig, seconds: float, keys: Keys, loop: Any) -> Any:
        def count(key: str, payload: bytes, t: float) -> None:
            traffic[key] = traffic.get(key, 0) + 1
            payloads.setdefault(key, []).append(payload)
        loop.tap(count)
        return original(cfg, seconds, keys, loop)

    sim._fly = fly
    try:
        result = sim.simulate(cfg, SECONDS, record=path)
    finally:
        sim._fly = original
    return dict(path=path, cfg=cfg, result=result, traffic=traffic, payloads=payloads)


def test_a_recorded_flight_is_bit_identical_to_an_unrecorded_one(recorded: dict[str, Any]) -> None:
    plain = sim.simulate(recorded["cfg"], SECONDS)
    assert recorded["result"].data.tobytes() == plain.data.tobytes()
    assert recorded["result"].dropped == plain.dropped


def test_every_payload_on_the_bus_is_in_the_recording_as_it_was(recorded: dict[str, Any]) -> None:
    rec = read_recording(recorded["path"])
    assert rec.cut is None
    raw = {k: v for k, v in rec.counts().items() if rec.channels[k][0] == WIRE_ENCODING}
    assert raw == recorded["traffic"]
    keys = Keys()
    for topic in (Topic.TRUTH, Topic.IMU, Topic.RANGES, Topic.FIX, Topic.ANCHORS, Topic.ESTIMATE, Topic.CMD,
                  Topic.SETPOINT):
        assert raw[keys.key(topic)] > 0, topic
    for key, sent in recorded["payloads"].items():
        assert [m.data for m in rec.on(key)] == sent, key
        assert rec.channels[key][2]["uwbquad.type"] == (topic_of(keys, key)[1] or type(None)).TYPE
    assert rec.metadata["schema_version"] == str(SCHEMA_VERSION)
    assert json.loads(rec.metadata["config"])["seed"] == recorded["cfg"].seed


def test_the_mcap_reader_lists_every_channel_and_schema_with_counts(recorded: dict[str, Any]) -> None:
    with open(recorded["path"], "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    names = {s.name for s in summary.schemas.values()}
    assert names == set(FOXGLOVE_SCHEMAS) | set(PROJECT_SCHEMAS)
    by_topic = {c.topic: summary.statistics.channel_message_counts[c.id] for c in summary.channels.values()}
    rec = read_recording(recorded["path"])
    assert by_topic == rec.counts()
    n_truth = recorded["traffic"]["uwbquad/uav0/truth"]
    n_est = recorded["traffic"]["uwbquad/uav0/estimate"]
    assert by_topic["/pose/true"] == n_truth
    assert by_topic["/pose/estimate"] == by_topic["/estimate"] == n_est
    assert by_topic["/tf"] == n_truth + n_est
    assert by_topic["/uwb/fix"] == recorded["traffic"]["uwbquad/uav0/uwb/fix"]
    assert by_topic["/scene/anchors"] == recorded["traffic"]["uwbquad/uav0/uwb/anchors"]
    assert {"/uwb/ranges", "/scene/rays", "/cmd", "/health/estimator"} <= set(by_topic)


def test_foxglove_and_json_channels_validate_against_their_schemas(recorded: dict[str, Any]) -> None:
    rec = read_recording(recorded["path"])
    validators = {}
    for name, (encoding, data) in rec.schemas.items():
        assert encoding == "jsonschema"
        schema = json.loads(data)
        jsonschema.Draft202012Validator.check_schema(schema)
        validators[name] = jsonschema.Draft202012Validator(schema)
    checked: dict[str, int] = {}
    for m in rec.messages:
        if m.encoding != "json":
            continue
        validators[m.schema].validate(json.loads(m.data))
        checked[m.schema] = checked.get(m.schema, 0) + 1
    assert set(checked) == set(FOXGLOVE_SCHEMAS) | set(PROJECT_SCHEMAS)
    # Units are in the JSON channels' descriptions.
    fix = PROJECT_SCHEMAS["uwbquad.Fix"]["properties"]
    assert ", m" in fix["x"]["description"] and ", s" in fix["stamp"]["description"]


def test_a_pose_that_breaks_the_schema_is_refused() -> None:
    v = jsonschema.Draft202012Validator(FOXGLOVE_SCHEMAS["foxglove.PoseInFrame"])
    bad = {"timestamp": {"sec": 1, "nsec": 0}, "frame_id": "world",
           "pose": {"position": {"x": 0.0, "y": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}}
    assert not v.is_valid(bad)


def test_a_payload_that_does_not_decode_is_kept_and_counted(tmp_path: Path) -> None:
    path = tmp_path / "r.mcap"
    with McapRecorder(path, Keys()) as recorder:
        recorder.put("uwbquad/uav0/uwb/fix", b"\x01garbage", 1.0)
    assert recorder.stats.undecodable == 1
    rec = read_recording(path)
    assert [m.data for m in rec.on("uwbquad/uav0/uwb/fix")] == [b"\x01garbage"]


_LONG_FLIGHT = """
import sys
from uwbquad.common.config import StackConfig
from uwbquad.flight.sim import simulate
simulate(StackConfig(), 1e6, record=sys.argv[1])
"""


def test_a_recording_cut_by_kill_9_is_readable_up_to_its_last_complete_chunk(tmp_path: Path) -> None:
    path = tmp_path / "cut.mcap"
    proc = subprocess.Popen([sys.executable, "-c", _LONG_FLIGHT, str(path)])
    try:
        wait_for(lambda: path.exists() and path.stat().st_size > 300_000, 120.0, "a few chunks on disk")
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    rec = read_recording(path)
    assert rec.cut is not None  # no footer: it was cut
    truth = list(rec.on("uwbquad/uav0/truth"))
    assert len(truth) >= 100
    stamps = [m.log_time for m in truth]
    assert stamps == sorted(stamps)
    # Whole chunks only: each flushed second of the flight is there, in full, and nothing after.
    seconds = (stamps[-1] - stamps[0]) / 1e9
    assert len(truth) == round(seconds * 100) + 1


def test_ctrl_c_closes_the_recording_cleanly(tmp_path: Path) -> None:
    path = tmp_path / "stopped.mcap"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", "uwbquad.app.cli", "sim", "--seconds", "1e6", "--record",
                             str(path), "--out", str(tmp_path / "out")], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        wait_for(lambda: path.exists() and path.stat().st_size > 200_000, 120.0, "the recording under way")
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=60) == 130
    finally:
        if proc.poll() is None:
            proc.kill()
    rec = read_recording(path)
    assert rec.cut is None
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count == len(rec.messages) > 0
    assert np.all(np.diff([m.log_time for m in rec.on("uwbquad/uav0/truth")]) > 0)


def _held_writer(recorder: McapRecorder) -> Any:
    """Hold `recorder`'s writer thread at its first message until the returned event is set: a writer
    that cannot keep up."""
    import threading

    release = threading.Event()
    write = recorder._write

    def slow(key: str, payload: bytes, t: float) -> None:
        release.wait()
        write(key, payload, t)

    recorder._write = slow  # type: ignore[method-assign]
    return release


def _put_in_a_thread(recorder: McapRecorder, n: int, size: int) -> Any:
    import threading

    thread = threading.Thread(target=lambda: [recorder.put("uwbquad/uav0/uwb/fix", bytes(size), 0.01 * i)
                                              for i in range(n)], daemon=True)
    thread.start()
    return thread


def test_a_recorder_whose_writer_is_behind_never_waits_and_counts_what_it_leaves_out(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    path = tmp_path / "behind.mcap"
    recorder = McapRecorder(path, Keys(), max_queued_bytes=10_000)
    release = _held_writer(recorder)
    puts = _put_in_a_thread(recorder, 100, 1000)
    wait_for(lambda: not puts.is_alive(), 60.0, "100 puts returning while the writer is held")
    release.set()
    with caplog.at_level("WARNING"):
        recorder.close()
    # 1100 bytes each with the item's cost: 9 fit in 10 000 bytes, the other 91 are left out and counted.
    assert recorder.stats.raw == {"uwbquad/uav0/uwb/fix": 9}
    assert recorder.stats.dropped == {"uwbquad/uav0/uwb/fix": 91} and recorder.stats.dropped_bytes == 91_000
    assert "91 messages (91000 bytes) left out" in caplog.text
    rec = read_recording(path)
    assert len(list(rec.on("uwbquad/uav0/uwb/fix"))) == 9
    assert rec.dropped_by_recorder == 91 and rec.recorder["dropped_bytes"] == "91000"


def test_a_recorder_that_waits_for_its_writer_loses_nothing_and_holds_its_bound(tmp_path: Path) -> None:
    path = tmp_path / "waited.mcap"
    recorder = McapRecorder(path, Keys(), max_queued_bytes=10_000, overflow="wait")
    release = _held_writer(recorder)
    puts = _put_in_a_thread(recorder, 30, 1000)
    wait_for(lambda: recorder._queued == 9 * 1100, 60.0, "the queue full")
    assert puts.is_alive()  # waiting for room: the writer is held, and the queue is at its bound
    release.set()
    wait_for(lambda: not puts.is_alive(), 60.0, "the puts to finish once the writer runs")
    recorder.close()
    assert recorder.stats.raw == {"uwbquad/uav0/uwb/fix": 30} and recorder.stats.dropped == {}
    assert read_recording(path).dropped_by_recorder == 0
