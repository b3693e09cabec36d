"""The estimator shell on the deterministic bus: when it (re-)initialises, and what it publishes."""

from __future__ import annotations

from uwbquad.common.bus.sim_bus import SimLoop
from uwbquad.common.config import EstimatorConfig
from uwbquad.common.keys import Keys, Topic
from uwbquad.common.messages import Estimate, EstimatorCommand, UwbFix
from uwbquad.services.estimator.service import EstimatorService

KEYS = Keys("test", "uav0")


def _fly(fixes: list[tuple[float, float, int]], cfg: EstimatorConfig | None = None) -> list[Estimate]:
    loop = SimLoop(0)
    EstimatorService(loop.bus("estimator", KEYS), cfg or EstimatorConfig(kind="mcc_kf"))
    src = loop.bus("uwb", KEYS)
    got: list[Estimate] = []
    loop.bus("probe", KEYS).subscribe(Topic.ESTIMATE, Estimate, got.append)
    for k, (x, y, n_used) in enumerate(fixes):
        t = 0.05 * (k + 1)
        loop.schedule(t, src.publish, Topic.FIX, UwbFix(stamp=t, position=[x, y, 1.0], n_used=n_used,
                                                            residual_rms=0.0, filtered=False))
    loop.run_until(0.05 * (len(fixes) + 1))
    return got


def test_it_starts_only_at_two_agreeing_real_fixes() -> None:
    # A zero fix, a median still averaging that zero in (1.5, 1.5), then two fixes that agree.
    got = _fly([(0.0, 0.0, 0), (1.5, 1.5, 6), (3.0, 3.0, 6), (3.01, 2.99, 6), (3.0, 3.0, 6)])
    assert len(got) == 2  # nothing is published before the filter has started
    assert (got[0].state[6], got[0].state[8]) == (3.01, 2.99)


def test_a_reset_waits_again_for_two_agreeing_fixes() -> None:
    loop = SimLoop(0)
    service = EstimatorService(loop.bus("estimator", KEYS), EstimatorConfig(kind="mcc_kf"))
    src = loop.bus("uwb", KEYS)
    for k, (x, y) in enumerate([(3.0, 3.0), (3.0, 3.0)]):
        t = 0.05 * (k + 1)
        loop.schedule(t, src.publish, Topic.FIX, UwbFix(stamp=t, position=[x, y, 1.0], n_used=6,
                                                            residual_rms=0.0, filtered=False))
    loop.run_until(0.2)
    assert service.core.initialised
    src.publish(Topic.ESTIMATOR_CMD, EstimatorCommand(stamp=0.2, kind="kf", sigma=3.0, reset=True))
    loop.run_until(0.25)
    assert not service.core.initialised and service.core.kind == "kf"


def test_a_locked_out_mcc_kf_never_reinitialises_at_a_failed_fix() -> None:
    # Started at (3, 3); the fixes then say (2, 4), 63 sqrt(R) away, so L_k ~ 0 and the filter locks
    # out; the third locked step is a failed fix published as (0, 0).
    fixes = [(3.0, 3.0, 6), (3.0, 3.0, 6), (2.0, 4.0, 6), (2.0, 4.0, 6), (0.0, 0.0, 0), (2.0, 4.0, 6),
             (2.0, 4.0, 6)]
    got = _fly(fixes, EstimatorConfig(kind="mcc_kf", relock_after=3))
    assert len(got) == 6
    assert all(abs(e.state[6]) + abs(e.state[8]) > 4.0 for e in got)  # never at (0, 0)
    # Re-initialised at the second of the two agreeing real fixes after the failed one.
    assert (got[-1].state[6], got[-1].state[8]) == (2.0, 4.0)
    assert (got[-2].state[6], got[-2].state[8]) != (2.0, 4.0)
