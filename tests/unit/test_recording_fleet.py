"""A fleet's recording (`sim --vehicles N --record`, flight.mcap_io with each vehicle's Keys): every
vehicle's keys as wire channels, its Foxglove views under its own topics and frames, and `replay
--vehicle ID` re-running one vehicle's estimator to its recorded estimates exactly."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from tests.cli import run_cli
from uwbquad.common.config import StackConfig, grid_fleet
from uwbquad.common.keys import Keys, Topic
from uwbquad.common.messages import Estimate, decode
from uwbquad.flight import sim
from uwbquad.flight.foxglove import FoxgloveViews
from uwbquad.flight.mcap_io import WIRE_ENCODING, McapRecorder, config_metadata, read_recording
from uwbquad.flight.rangelog import RecordingError
from uwbquad.flight.replay import replay

SECONDS = 6.0
VEHICLES = ("uav0", "uav1")
# The views one wire message gives: (wire topic, view channel without the vehicle prefix) per view.
VIEWS_OF = {Topic.TRUTH: ("/pose/true", "/tf"), Topic.ESTIMATE: ("/pose/estimate", "/tf", "/estimate"),
            Topic.FIX: ("/uwb/fix",), Topic.ANCHORS: ("/scene/anchors",), Topic.CMD: ("/cmd",)}

pytestmark = pytest.mark.usefixtures("keep_signal_handlers")



@pytest.fixture(scope="module")
def fleet(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """`sim --vehicles 2` recorded, with the payloads its loop carried counted by a second tap."""
    path = tmp_path_factory.mktemp("fleet") / "fleet.mcap"
    cfg = grid_fleet(StackConfig(), 2)
    traffic: dict[str, int] = {}
    original = sim._fly_fleet

    def fly(cfg: StackConfig, fleet: Any, seconds: float, loop: Any, record_rows: bool) -> Any:
        def count(key: str, payload: bytes, t: float) -> None:
            traffic[key] = traffic.get(key, 0) + 1
        loop.tap(count)
        return original(cfg, fleet, seconds, loop, record_rows)

    sim._fly_fleet = fly  # type: ignore[assignment]
    try:
        results = sim.simulate_fleet(cfg, SECONDS, record=path)
    finally:
        sim._fly_fleet = original  # type: ignore[assignment]
    return dict(path=path, cfg=cfg, results=results, traffic=traffic)


def test_a_recorded_fleet_flies_bit_identical_to_an_unrecorded_one(fleet: dict[str, Any]) -> None:
    plain = sim.simulate_fleet(fleet["cfg"], SECONDS)
    for v in VEHICLES:
        assert fleet["results"][v].data.tobytes() == plain[v].data.tobytes()


def test_every_vehicles_keys_are_recorded_as_the_bus_carried_them(fleet: dict[str, Any]) -> None:
    rec = read_recording(fleet["path"])
    assert rec.cut is None
    raw = {k: n for k, n in rec.counts().items() if rec.channels[k][0] == WIRE_ENCODING}
    assert raw == fleet["traffic"]
    for v in VEHICLES:
        keys = Keys("uwbquad", v)
        for topic in (Topic.TRUTH, Topic.IMU, Topic.FIX, Topic.ESTIMATE, Topic.CMD, Topic.SETPOINT):
            assert raw[keys.key(topic)] > 0, (v, topic)
    assert {k.split("/")[1] for k in raw} == set(VEHICLES)
    assert json.loads(rec.metadata["vehicles"]) == list(VEHICLES) and "vehicle" not in rec.metadata
    assert json.loads(rec.metadata["config"])["vehicles"] == [
        {"id": v.id, "start": list(v.start), "setpoint": list(v.setpoint)} for v in fleet["cfg"].vehicles]


def test_each_vehicle_has_its_own_foxglove_channels_counted_from_its_own_traffic(fleet: dict[str, Any]) -> None:
    rec = read_recording(fleet["path"])
    counts = rec.counts()
    for v in VEHICLES:
        keys = Keys("uwbquad", v)
        expected: dict[str, int] = {}
        for topic, views in VIEWS_OF.items():
            for view in views:
                expected[view] = expected.get(view, 0) + fleet["traffic"][keys.key(topic)]
        for view, n in expected.items():
            assert counts[f"/{v}{view}"] == n, (v, view)
    views = [c for c, (encoding, _, _) in rec.channels.items() if encoding == "json"]
    assert all(c.split("/")[1] in VEHICLES for c in views), views


def test_each_vehicles_frames_are_its_own_under_the_shared_world(fleet: dict[str, Any]) -> None:
    rec = read_recording(fleet["path"])
    for v in VEHICLES:
        children = {t["child_frame_id"] for m in rec.on(f"/{v}/tf") for t in json.loads(m.data)["transforms"]}
        parents = {t["parent_frame_id"] for m in rec.on(f"/{v}/tf") for t in json.loads(m.data)["transforms"]}
        assert children == {f"{v}/body", f"{v}/estimate"} and parents == {"world"}


def test_replaying_one_vehicle_reproduces_its_recorded_estimates_exactly(fleet: dict[str, Any]) -> None:
    rec = read_recording(fleet["path"])
    recorded = [decode(m.data, Estimate) for m in rec.on("uwbquad/uav1/estimate")]
    other = [decode(m.data, Estimate) for m in rec.on("uwbquad/uav0/estimate")]
    result = replay(fleet["path"], vehicle="uav1")
    assert result.summary["vehicle"] == "uav1"
    assert len(result.estimates) == len(recorded) > 50
    for row, est in zip(result.estimates.tolist(), recorded, strict=True):
        assert (row[0], row[1], row[2]) == (est.stamp, est.state[6], est.state[8])
    vs = result.summary["vs_recorded"]
    assert vs["matched"] == len(recorded) and vs["max_abs_diff_m"] == 0 and vs["max_abs_state_diff"] == 0
    # uav1's own: uav0 flies elsewhere, and its estimates are not these.
    assert [e.state[6] for e in other] != [e.state[6] for e in recorded]


def test_sim_record_of_a_fleet_then_replay_of_a_vehicle_on_the_command_line(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "f.mcap"
    code, out, _ = run_cli(["sim", "--vehicles", "2", "--seconds", "3", "--out", str(tmp_path / "sim"),
                         "--record", str(path)], capsys)
    assert code == 0 and f"and {path}" in out
    code, out, _ = run_cli(["replay", str(path), "--fast", "--vehicle", "uav0", "--out", str(tmp_path / "r")], capsys)
    assert code == 0
    assert "estimates with range_mcc for uav0" in out and "largest difference 0 m" in out


@pytest.mark.parametrize("vehicle, words", [
    (None, "a fleet recording of uav0, uav1; choose one with --vehicle ID"),
    ("uav9", "--vehicle uav9: FILE records vehicles uav0, uav1"),
])
def test_a_fleet_replay_without_a_known_vehicle_is_one_line_naming_the_vehicles(
        fleet: dict[str, Any], vehicle: str | None, words: str, tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["replay", str(fleet["path"]), "--fast", "--out", str(tmp_path)]
    code, _, err = run_cli(argv + (["--vehicle", vehicle] if vehicle else []), capsys)
    assert code == 2
    assert err.count("\n") == 1, err
    assert words.replace("FILE", str(fleet["path"])) in err


def test_a_one_vehicle_recording_takes_its_own_id_and_refuses_another(tmp_path: Path,
                                                                      capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "one.mcap"
    sim.simulate(StackConfig(), 3.0, record=path)
    assert replay(path, vehicle="uav0").summary == replay(path).summary
    code, _, err = run_cli(["replay", str(path), "--fast", "--vehicle", "uav1", "--out", str(tmp_path)], capsys)
    assert code == 2 and err.count("\n") == 1
    assert f"--vehicle uav1: {path} records only uav0" in err


@pytest.mark.parametrize(("metadata", "words"), [
    ({"vehicles": "{bad"}, "metadata 'vehicles' is not a non-empty JSON list of vehicle ids"),
    ({"vehicles": '{"uav0": 1}'}, "metadata 'vehicles' is not a non-empty JSON list of vehicle ids"),
    ({"vehicles": "[]"}, "metadata 'vehicles' is not a non-empty JSON list of vehicle ids"),
    ({"vehicles": "[0, null]"}, "metadata 'vehicles' is not a non-empty JSON list of vehicle ids"),
    ({"vehicles": '["uav0", "uav0"]'}, "metadata 'vehicles' names a vehicle twice"),
    ({"vehicles": '["uav0", "a/b"]'}, "vehicle id must be letters, digits, '_' or '-', got 'a/b'"),
    ({"vehicles": '["uav0", "uav7"]', "config": json.dumps({"vehicles": [
        {"id": "uav0", "start": [0, 0, 0], "setpoint": [0, 0, 1]}]})},
     "its recorded configuration's vehicles (uav0) do not include the recorded vehicle uav7"),
    ({"config": "{bad"}, "metadata 'config' is not a stack configuration"),
    ({"config": "[1]"}, "metadata 'config' is not a stack configuration"),
])
def test_a_recording_with_broken_vehicle_metadata_is_one_line_naming_the_file(
        metadata: dict[str, str], words: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "hostile.mcap"
    with McapRecorder(path, [Keys("uwbquad", v) for v in VEHICLES], metadata=metadata):
        pass
    vehicle = "uav7" if "uav7" in words else "uav0"
    code, _, err = run_cli(["replay", str(path), "--fast", "--vehicle", vehicle, "--out", str(tmp_path)], capsys)
    assert code == 2 and err.count("\n") == 1, err
    assert f"{path}: " in err and words in err, err


def test_a_fleet_vehicle_with_no_messages_is_one_line_naming_it_not_an_empty_file(
        fleet: dict[str, Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # uav2's services never ran (or crashed): the file holds uav0's and uav1's messages, not nothing.
    path = tmp_path / "three.mcap"
    with McapRecorder(path, [Keys("uwbquad", v) for v in (*VEHICLES, "uav2")], overflow="wait",
                      metadata=config_metadata(grid_fleet(StackConfig(), 3))) as w:
        for m in read_recording(fleet["path"]).messages:
            if m.encoding == WIRE_ENCODING:
                w.put(m.channel, m.data, m.log_time / 1e9)
    code, _, err = run_cli(["replay", str(path), "--fast", "--vehicle", "uav2", "--out", str(tmp_path)], capsys)
    assert code == 2 and err.count("\n") == 1, err
    assert f"{path}: a fleet recording of uav0, uav1, uav2 with no messages of uav2" in err


def test_a_range_log_refuses_a_vehicle(tmp_path: Path) -> None:
    (tmp_path / "anchors.csv").write_text("anchor_id,x,y,z\n0,0,0,1\n")
    (tmp_path / "ranges.csv").write_text("t,anchor_id,range\n0.1,0,1.0\n")
    with pytest.raises(RecordingError, match="is a range log, which holds one vehicle"):
        replay(tmp_path, vehicle="uav0")


def test_a_one_vehicle_recorder_names_its_views_as_ever() -> None:
    assert FoxgloveViews().body == "body" and FoxgloveViews("uav3").body == "uav3/body"


def test_record_session_writes_a_fleet_bundle_as_its_vehicles_messages(fleet: dict[str, Any],
                                                                          tmp_path: Path) -> None:
    """A fleet process puts each topic's messages as bundles (common/bus/bundle.py): the recording
    holds each entry on its vehicle's key, as with bundling off; an entry of a vehicle not recorded
    is left out, and a malformed bundle is kept as it came."""
    import threading

    from uwbquad.common.bus.bundle import bundle_key, pack
    from uwbquad.flight.mcap_io import record_session

    src = read_recording(fleet["path"])
    truths = {v: next(m for m in src.messages if m.channel == f"uwbquad/{v}/truth") for v in VEHICLES}
    session, stop = _Session(), threading.Event()
    key = bundle_key("uwbquad", "truth")

    def ready() -> None:
        feed = session.subscribed["uwbquad/@fleet/**"]
        feed(_Sample(key, pack([*VEHICLES, "uav9"], [truths["uav0"].data, truths["uav1"].data, b"x"])))
        feed(_Sample(key, b"\xc1not a bundle"))
        stop.set()

    out = tmp_path / "bundled.mcap"
    record_session(session, fleet["cfg"], out, stop, on_ready=ready)
    wire = [(m.channel, m.data) for m in read_recording(out).messages if m.encoding == WIRE_ENCODING]
    assert wire == [("uwbquad/uav0/truth", truths["uav0"].data), ("uwbquad/uav1/truth", truths["uav1"].data),
                    (key, b"\xc1not a bundle")]


def test_a_fleet_recorder_refuses_vehicles_under_two_roots_or_twice(tmp_path: Path) -> None:
    from uwbquad.common.errors import ConfigError

    for keys in ([Keys("a", "uav0"), Keys("b", "uav1")], [Keys("a", "uav0"), Keys("a", "uav0")], []):
        with pytest.raises(ConfigError, match="recorder"):
            McapRecorder(tmp_path / "x.mcap", keys)


class _Sample:
    def __init__(self, key: str, payload: bytes) -> None:
        self.key_expr, self._payload = key, payload

    @property
    def payload(self) -> _Sample:
        return self

    def to_bytes(self) -> bytes:
        return self._payload


class _Session:
    """What record_session asks of a zenoh session: subscribers, each fed the samples given to `feed`."""

    def __init__(self) -> None:
        self.subscribed: dict[str, Any] = {}
        self.undeclared: list[str] = []

    def declare_subscriber(self, key: str, callback: Any) -> Any:
        self.subscribed[key] = callback
        session = self

        class _Sub:
            def undeclare(self) -> None:
                session.undeclared.append(key)
        return _Sub()


def test_record_session_of_a_fleet_subscribes_each_vehicle_and_writes_a_fleet_recording(
        fleet: dict[str, Any], tmp_path: Path) -> None:
    import threading

    from uwbquad.flight.mcap_io import record_session

    src = read_recording(fleet["path"])
    wire = [m for m in src.messages if m.encoding == WIRE_ENCODING][:400]
    session, stop = _Session(), threading.Event()

    def ready() -> None:  # the subscribers are declared: feed them what the sim carried, then stop
        for m in wire:
            prefix = "/".join(m.channel.split("/")[:2]) + "/**"
            session.subscribed[prefix](_Sample(m.channel, m.data))
        stop.set()

    out = tmp_path / "live.mcap"
    stats = record_session(session, fleet["cfg"], out, stop, on_ready=ready)
    assert set(session.subscribed) == set(session.undeclared) == {f"uwbquad/{v}/**" for v in VEHICLES} | {
        "uwbquad/@fleet/**"}
    rec = read_recording(out)
    assert json.loads(rec.metadata["vehicles"]) == list(VEHICLES)
    assert [(m.channel, m.data) for m in rec.messages if m.encoding == WIRE_ENCODING] == \
        [(m.channel, m.data) for m in wire]
    assert sum(stats.raw.values()) == len(wire)
    assert {c.split("/")[1] for c in stats.views} == set(VEHICLES)
    # One vehicle of the fleet (`record --vehicle uav1`): its configuration, a one-vehicle recording.
    one = tmp_path / "uav1.mcap"
    session, stop = _Session(), threading.Event()
    wire = [m for m in wire if m.channel.startswith("uwbquad/uav1/")]
    record_session(session, fleet["cfg"].fleet()[1], one, stop, on_ready=ready)
    assert set(session.subscribed) == {"uwbquad/uav1/**", "uwbquad/@fleet/**"}
    rec = read_recording(one)
    assert rec.metadata["vehicle"] == "uav1" and "vehicles" not in rec.metadata
    assert "/pose/true" in rec.channels and "/uav1/pose/true" not in rec.channels
