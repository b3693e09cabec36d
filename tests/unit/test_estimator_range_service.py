"""The range estimator (kind "range_mcc") in the estimator shell: it starts only at a validated fix,
fuses each RangeSet at its stamp, publishes the Estimate at the estimator's rate whatever the ranging
schedule and the per-anchor health after every update, and holds the vehicle when an anchor goes NLOS."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from uwbquad.common.bus.sim_bus import SimLoop
from uwbquad.common.config import EstimatorConfig, StackConfig, UwbConfig
from uwbquad.common.keys import Keys, Topic
from uwbquad.common.messages import AnchorHealthSet, AnchorLayout, Estimate, EstimatorCommand, RangeSet, UwbFix
from uwbquad.common.model import X, Y
from uwbquad.common.vocabulary import EstimatorKind, RangingSchedule
from uwbquad.flight.sim import simulate
from uwbquad.services.estimator.service import EstimatorService

KEYS = Keys("test", "uav0")
ANCHORS = np.array([a.position for a in UwbConfig().anchors])
IDS = [a.id for a in UwbConfig().anchors]
TAG = np.array([3.0, 3.0, 1.0])


class Rig:
    """An estimator service on the deterministic bus with a hand-driven UWB source."""

    def __init__(self, cfg: EstimatorConfig | None = None) -> None:
        self.loop = SimLoop(0)
        self.service = EstimatorService(self.loop.bus("estimator", KEYS),
                                        cfg or EstimatorConfig(kind=EstimatorKind.RANGE_MCC))
        self.src = self.loop.bus("uwb", KEYS)
        self.estimates: list[Estimate] = []
        self.health: list[AnchorHealthSet] = []
        probe = self.loop.bus("probe", KEYS)
        probe.subscribe(Topic.ESTIMATE, Estimate, self.estimates.append)
        probe.subscribe(Topic.ANCHOR_HEALTH, AnchorHealthSet, self.health.append)
        self.src.publish(Topic.ANCHORS, AnchorLayout(
            stamp=0.0, anchor_ids=IDS, positions=ANCHORS.ravel().tolist(), occluded=[False] * 6,
            nlos_bias=[0.0] * 6, nlos_spread=[0.0] * 6, nlos_dropout=[0.0] * 6, heavy_tail=[False] * 6))

    def round(self, t: float, tag: np.ndarray = TAG, fix: np.ndarray | None = None, bias: float = 0.0) -> None:
        r = np.linalg.norm(ANCHORS - tag, axis=1)
        r[2] += bias
        self.loop.schedule(t, self.src.publish, Topic.RANGES, RangeSet(
            stamp=t, anchor_ids=IDS, ranges=r.tolist(), valid=[True] * 6, nlos=[False] * 6))
        p = tag if fix is None else fix
        self.loop.schedule(t, self.src.publish, Topic.FIX, UwbFix(
            stamp=t, position=p.tolist(), n_used=6, residual_rms=0.0, filtered=False))


def test_it_starts_only_at_a_fix_that_the_ranges_confirm() -> None:
    rig = Rig()
    wrong = TAG + np.array([2.0, 0.0, 0.0])
    for k in range(1, 4):
        rig.round(0.05 * k, fix=wrong)  # the ranges say TAG: the fix is refused
    rig.loop.run_until(0.18)
    assert rig.estimates == [] and not rig.service.range_core.running
    for k in range(4, 8):
        rig.round(0.05 * k)
    rig.loop.run_until(0.4)
    assert rig.service.range_core.running
    assert rig.estimates and all(e.estimator == "range_mcc" for e in rig.estimates)
    last = rig.estimates[-1]
    assert (last.state[X], last.state[Y]) == pytest.approx((3.0, 3.0), abs=1e-3)


def test_the_health_follows_every_update_and_flags_a_biased_anchor() -> None:
    rig = Rig()
    for k in range(1, 201):  # 10 s; anchor 2 reads 0.6 m long from 2 s on
        rig.round(0.05 * k, bias=0.6 if k > 40 else 0.0)
    rig.loop.run_until(10.05)
    assert len(rig.health) == len(rig.estimates) == 199  # every round after the one that started it
    last = rig.health[-1]
    assert last.anchor_ids == IDS
    assert last.nlos[2] and not any(last.nlos[:2] + last.nlos[3:])
    assert last.bias[2] == pytest.approx(0.6, abs=0.1)
    e = rig.estimates[-1]
    assert np.hypot(e.state[X] - 3.0, e.state[Y] - 3.0) < 0.02


def test_one_range_per_slot_still_gives_one_estimate_per_period() -> None:
    rig = Rig()
    rig.round(0.05)  # started by a whole round and its fix
    slot = 0.05 / 6
    for k in range(1, 121):  # 1 s of single ranges
        t = 0.05 + slot * k
        i = (k - 1) % 6
        r = float(np.linalg.norm(ANCHORS[i] - TAG))
        rig.loop.schedule(t, rig.src.publish, Topic.RANGES, RangeSet(
            stamp=t, anchor_ids=[IDS[i]], ranges=[r], valid=[True], nlos=[False]))
    rig.loop.run_until(1.1)
    assert len(rig.health) == 120  # the starting round came before its fix: not fused
    stamps = np.array([e.stamp for e in rig.estimates])
    np.testing.assert_allclose(np.diff(stamps), 0.05, atol=1e-9)


def test_a_switch_to_range_mcc_and_back_restarts_the_core_that_takes_over() -> None:
    rig = Rig(EstimatorConfig(kind=EstimatorKind.MCC_KF))
    for k in range(1, 5):
        rig.round(0.05 * k)
    rig.loop.run_until(0.22)
    assert rig.service.core.initialised and {e.estimator for e in rig.estimates} == {"mcc_kf"}
    rig.src.publish(Topic.ESTIMATOR_CMD, EstimatorCommand(stamp=0.22, kind=EstimatorKind.RANGE_MCC, sigma=3.0,
                                                          reset=False))
    for k in range(5, 9):
        rig.round(0.05 * k)
    rig.loop.run_until(0.42)
    assert rig.estimates[-1].estimator == "range_mcc"
    rig.src.publish(Topic.ESTIMATOR_CMD, EstimatorCommand(stamp=0.42, kind=EstimatorKind.KF, sigma=3.0,
                                                          reset=False))
    rig.loop.run_until(0.43)
    assert not rig.service.core.initialised  # waits for two agreeing fixes again


@pytest.mark.parametrize("schedule", list(RangingSchedule))
def test_the_stack_holds_the_vehicle_with_an_anchor_occluded(schedule: RangingSchedule) -> None:
    base = StackConfig()
    cfg = replace(base, estimator=replace(base.estimator, kind=EstimatorKind.RANGE_MCC),
                  uwb=replace(base.uwb, schedule=schedule))
    flight = simulate(cfg, 40.0)  # anchor 2 is occluded (+0.6 m + N(0, 0.3 m)) from 27 s
    assert not flight.summary["diverged"]
    assert flight.summary["rmse_est_vs_true"] < 0.06
