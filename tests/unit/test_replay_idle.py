"""A recording with a long pause replays without stepping through it: the replay's timers (health, a
dashboard's scene) do not tick through the pause and a paced replay does not wait for it; what the
estimator computes is the same as without the skip."""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

import msgspec
import pytest

from uwbquad.common.config import StackConfig
from uwbquad.common.keys import Keys, Topic
from uwbquad.common.messages import ServiceHealth, decode, encode
from uwbquad.flight import replay as replay_module
from uwbquad.flight.mcap_io import WIRE_ENCODING, McapRecorder, read_recording, topic_of
from uwbquad.flight.replay import replay
from uwbquad.flight.sim import simulate

PAUSE = 2000.0  # s: the recording's pause (a stack stopped and started again, its recorder left running)
CUT = 4.0  # s: where it falls
INPUT_STAMPS = ("stamp", "fix_stamp", "imu_stamp", "cmd_stamp")


class _Clock(threading.Event):
    """A stop event whose waits return at once: `longest` is the longest wait (s) a paced replay asked for
    (as they return at once, the last of a stretch asks for about the whole stretch / time_scale)."""

    def __init__(self) -> None:
        super().__init__()
        self.longest = 0.0

    def wait(self, timeout: float | None = None) -> bool:
        self.longest = max(self.longest, timeout or 0.0)
        return False


@pytest.fixture(scope="module")
def recordings(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """(a sim recording, the same with its messages after CUT s shifted by PAUSE s, stamps included)."""
    folder = tmp_path_factory.mktemp("pause")
    simulate(StackConfig(), 8.0, record=folder / "flight.mcap")
    rec = read_recording(folder / "flight.mcap")
    keys = Keys(rec.metadata["root"], rec.metadata["vehicle"])
    meta = {k: v for k, v in rec.metadata.items() if k not in ("schema_version", "root", "vehicle")}
    with McapRecorder(folder / "paused.mcap", keys, metadata=meta) as w:
        for m in rec.messages:
            if m.encoding != WIRE_ENCODING:
                continue
            t, data = m.log_time / 1e9, m.data
            if t > CUT:
                msg = decode(data, topic_of(keys, m.channel)[1])  # type: ignore[arg-type]
                later = {f: getattr(msg, f) + PAUSE for f in INPUT_STAMPS if getattr(msg, f, -1.0) >= 0}
                data, t = encode(msgspec.structs.replace(msg, **later)), t + PAUSE
            w.put(m.channel, data, t)
    return folder / "flight.mcap", folder / "paused.mcap"


def _health_heard(path: Path, **kw: Any) -> tuple[Any, int]:
    heard: list[ServiceHealth] = []

    def observe(bus: Any, cfg: StackConfig) -> None:
        bus.subscribe(Topic.HEALTH, ServiceHealth, heard.append, service="estimator")

    return replay(path, observe=observe, **kw), len(heard)


def test_a_pause_in_a_recording_is_not_ticked_through(recordings: tuple[Path, Path]) -> None:
    plain, paused = recordings
    _, ticks = _health_heard(plain)
    result, ticks_paused = _health_heard(paused)
    assert ticks_paused <= ticks + 2 * replay_module.IDLE_MARGIN + 2  # one a second, but not through the pause
    before = result.estimates[result.estimates[:, 0] < CUT]
    same = replay(plain).estimates
    assert len(before) > 50
    assert (before[:, :9] == same[:len(before), :9]).all()  # what the estimator computed is untouched


def test_a_paced_replay_does_not_wait_through_a_pause(recordings: tuple[Path, Path]) -> None:
    plain, paused = recordings
    clocks = _Clock(), _Clock()
    for path, clock in zip((plain, paused), clocks, strict=True):
        replay(path, time_scale=1.0, stop=clock)
    assert 1.0 < clocks[1].longest <= clocks[0].longest + 2 * replay_module.IDLE_MARGIN


def test_a_range_log_with_a_pause_of_a_billion_seconds_is_not_ticked_through(tmp_path: Path) -> None:
    folder = tmp_path / "log"
    folder.mkdir()
    anchors = {1: (0.0, 0.0, 0.0), 2: (10.0, 0.0, 0.5), 3: (0.0, 10.0, 1.0), 4: (10.0, 10.0, 2.5)}
    (folder / "anchors.csv").write_text("id,x,y,z\n" + "".join(f"{a},{x},{y},{z}\n"
                                                                for a, (x, y, z) in anchors.items()))
    lines = ["stamp,anchor_id,range"]
    for k in range(80):
        t = 0.05 * k + (1e9 if k >= 40 else 0.0)
        lines += [f"{t:.2f},{a},{((5 - x) ** 2 + (5 - y) ** 2 + (1 - z) ** 2) ** 0.5:.3f}"
                  for a, (x, y, z) in anchors.items()]
    (folder / "ranges.csv").write_text("\n".join(lines) + "\n")
    result, ticks = _health_heard(folder)
    assert ticks <= 4 + 2 * replay_module.IDLE_MARGIN + 2
    assert result.summary["epochs"] == 80
