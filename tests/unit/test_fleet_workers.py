"""A deterministic fleet cut over worker processes (simulate_fleet workers=K): every vehicle flies
bit for bit as on one loop, whatever the split, and what cannot be split is refused by name."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from tests.cli import run_cli
from uwbquad.common.config import LinkConfig, StackConfig, grid_fleet
from uwbquad.common.errors import ConfigError
from uwbquad.flight.sim import SimResult, fleet_groups, simulate_fleet

SECONDS = 3.0
VEHICLES = 4


@pytest.fixture(scope="module")
def one_loop() -> tuple[StackConfig, dict[str, SimResult]]:
    # A jittery, lossy fix link: its Generator is seeded per vehicle (services.graph.link_seed).
    link = LinkConfig("estimator", "uwb/fix", delay=0.01, jitter=0.005, loss=0.2)
    cfg = grid_fleet(replace(StackConfig(), links=(link,)), VEHICLES)
    return cfg, simulate_fleet(cfg, SECONDS)


def test_the_groups_are_contiguous_balanced_and_cover_the_fleet() -> None:
    assert fleet_groups(3, 2) == [range(0, 2), range(2, 3)]
    assert fleet_groups(4, 3) == [range(0, 2), range(2, 3), range(3, 4)]
    assert fleet_groups(50, 2) == [range(0, 25), range(25, 50)]
    for n, k in ((1, 1), (7, 3), (100, 7)):
        groups = fleet_groups(n, k)
        assert [i for g in groups for i in g] == list(range(n))
        assert max(map(len, groups)) - min(map(len, groups)) <= 1


# 2: an even split; 3: uneven (2 + 1 + 1), so a worker's first vehicle is not the fleet's; 9: capped
# at one worker per vehicle. A worker that numbered its vehicles from 0, or took its group for the
# fleet, would give them another vehicle's streams, link seeds (the fixes' link drops and delays
# them) or UWB tag slot.
@pytest.mark.parametrize("workers", [2, 3, 9])
def test_every_vehicle_flies_bit_for_bit_as_on_one_loop(workers: int,
                                                        one_loop: tuple[StackConfig, dict[str, SimResult]]) -> None:
    cfg, alone = one_loop
    split = simulate_fleet(cfg, SECONDS, workers=workers)
    assert list(split) == [v.vehicle for v in cfg.fleet()]  # fleet order
    for vehicle, res in split.items():
        assert res.data.shape[0] > 0 and sum(res.dropped["estimator"].values()) > 0  # the link drew
        assert np.array_equal(res.data, alone[vehicle].data), vehicle
        assert res.summary == alone[vehicle].summary, vehicle
        assert res.dropped == alone[vehicle].dropped, vehicle
        assert res.services == {}  # the live services stayed in their worker
    assert set(alone["uav0"].services) == {"plant", "uwb", "estimator", "controller"}


@pytest.mark.parametrize("workers", [0, -1, 1.5, True, "2", 101])
def test_a_bad_worker_count_is_refused_naming_it(workers: object) -> None:
    with pytest.raises(ConfigError, match=f"workers must be .*got {workers!r}".replace("(", r"\(")):
        simulate_fleet(grid_fleet(StackConfig(), 2), 1.0, workers=workers)  # type: ignore[arg-type]


def test_a_fleet_recording_over_workers_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "fleet.mcap"
    with pytest.raises(ConfigError, match="fleet recording needs workers = 1, got 2"):
        simulate_fleet(grid_fleet(StackConfig(), 2), 1.0, record=path, workers=2)
    assert not path.exists()


@pytest.mark.usefixtures("keep_signal_handlers")
def test_sim_with_workers_writes_the_files_of_one_process(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    for workers in ("1", "2"):
        run = run_cli(["sim", "--vehicles", "3", "--seconds", "2", "--workers", workers,
                       "--out", str(tmp_path / workers)], capsys)
        assert run.code == 0, run.err
    for vehicle in ("uav0", "uav1", "uav2"):
        for name in ("flight.csv", "summary.json"):
            one, two = (tmp_path / w / vehicle / name for w in ("1", "2"))
            assert one.read_bytes() == two.read_bytes(), (vehicle, name)
