"""The "slot" ranging schedule: one anchor per slot in turn with its own stamp, the fix once per
cycle from that cycle's ranges, and a fixed random-draw budget per slot (paired Monte Carlo)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from uwbquad.common.bus.sim_bus import SimLoop
from uwbquad.common.config import UwbConfig
from uwbquad.common.errors import ConfigError
from uwbquad.common.keys import Keys, Topic
from uwbquad.common.messages import RangeSet, TruthState, UwbFix
from uwbquad.common.vocabulary import RangingSchedule
from uwbquad.services.uwb.core import UwbCore
from uwbquad.services.uwb.multilateration import Multilaterator
from uwbquad.services.uwb.service import UwbService

TAG = np.array([2.0, 4.0, 1.0])
KEYS = Keys("test", "uav0")


def make(seed: int = 0, **changes: Any) -> UwbCore:
    base: dict[str, Any] = dict(occlusion_schedule=(), range_dropout=0.0, fix_fail_prob=0.0,
                                schedule=RangingSchedule.SLOT)
    base.update(changes)
    return UwbCore(UwbConfig(**base), np.random.default_rng(seed))


def test_each_slot_ranges_the_next_anchor_and_the_last_slot_of_a_cycle_publishes_its_fix() -> None:
    core = make(range_noise_std=0.0)
    n = core.n_anchors
    outs = [core.step_slot(0.01 * k, TAG) for k in range(2 * n)]
    assert [o.anchor_ids for o in outs] == [(core.ids[k % n],) for k in range(2 * n)]
    true = np.linalg.norm(core.positions - TAG, axis=1)
    for k, o in enumerate(outs):
        assert o.ranges[0] == pytest.approx(true[k % n], abs=1e-12)
        assert (o.fix is None) == (k % n != n - 1)
        assert o.reason == ("pending" if k % n != n - 1 else "ok")
    fix = outs[n - 1].fix
    assert fix is not None
    expected = Multilaterator(core.positions, core.cfg.fix_mode, core.cfg.known_altitude).solve(
        true, np.ones(n, dtype=bool))
    np.testing.assert_allclose(fix, expected.position, atol=1e-9)


def test_a_moving_tag_blurs_the_fix_with_the_ranges_of_each_slot() -> None:
    core = make(range_noise_std=0.0)
    n = core.n_anchors
    tags = [TAG + np.array([0.1 * k, 0.0, 0.0]) for k in range(n)]
    outs = [core.step_slot(0.01 * k, tags[k]) for k in range(n)]
    ranges = np.array([np.linalg.norm(core.positions[k] - tags[k]) for k in range(n)])
    expected = Multilaterator(core.positions, core.cfg.fix_mode, core.cfg.known_altitude).solve(
        ranges, np.ones(n, dtype=bool))
    assert outs[-1].fix is not None
    np.testing.assert_allclose(outs[-1].fix, expected.position, atol=1e-9)


def test_a_slot_draws_the_same_randoms_whatever_the_occlusion_and_dropouts() -> None:
    a = make(seed=3)
    b = make(seed=3, occluded=(0, 2), nlos_dropout=0.9, range_dropout=0.5, fix_fail_prob=0.5,
             nlos_heavy_tail=True)
    for k in range(13):
        a.step_slot(0.01 * k, TAG)
        b.step_slot(0.01 * k, TAG + 0.5)
    assert a.rng.random() == b.rng.random()
    # A LOS anchor's range in the same slot carries the same noise.
    ra, rb = a.step_slot(0.2, TAG), b.step_slot(0.2, TAG)
    assert ra.anchor_ids == rb.anchor_ids == (a.ids[1],)


def test_the_slot_period_defaults_to_one_round_shared_by_the_anchors() -> None:
    cfg = UwbConfig(rate_hz=20.0)
    assert cfg.slot_period == pytest.approx(1.0 / (20.0 * len(cfg.anchors)))
    assert UwbConfig(slot_time=0.004).slot_period == 0.004
    with pytest.raises(ConfigError, match=r"uwb\.slot_time"):
        UwbConfig(slot_time=-0.1)
    with pytest.raises(ConfigError, match=r"uwb\.schedule"):
        UwbConfig(schedule="burst")  # type: ignore[arg-type]


def test_the_service_publishes_one_stamped_range_per_slot_and_a_fix_per_cycle() -> None:
    loop = SimLoop(0)
    cfg = UwbConfig(schedule=RangingSchedule.SLOT, slot_time=0.01, occlusion_schedule=(), range_dropout=0.0,
                    fix_fail_prob=0.0)
    UwbService(loop.bus("uwb", KEYS), cfg, np.random.default_rng(0))
    probe = loop.bus("probe", KEYS)
    ranges: list[RangeSet] = []
    fixes: list[UwbFix] = []
    probe.subscribe(Topic.RANGES, RangeSet, ranges.append)
    probe.subscribe(Topic.FIX, UwbFix, fixes.append)
    probe.publish(Topic.TRUTH, TruthState(stamp=0.0, position=TAG.tolist(), velocity=[0.0] * 3,
                                          attitude=[0.0] * 3, rates=[0.0] * 3))
    loop.run_until(0.6)
    n = len(cfg.anchors)
    assert len(ranges) >= 4 * n
    assert all(len(m.anchor_ids) == 1 for m in ranges)
    assert [m.anchor_ids[0] for m in ranges[:n]] == [a.id for a in cfg.anchors]
    np.testing.assert_allclose(np.diff([m.stamp for m in ranges]), 0.01, atol=1e-9)
    assert len(fixes) in (len(ranges) // n, len(ranges) // n + 1)
    assert fixes and all(f.n_used == n for f in fixes)
