import numpy as np

from uwbquad.common.config import StackConfig
from uwbquad.services.plant.core import PlantCore


def _pair() -> tuple[PlantCore, PlantCore]:
    cfg = StackConfig().plant
    return tuple(PlantCore(cfg, np.random.default_rng(3), imu_rng=np.random.default_rng(4)) for _ in range(2))  # type: ignore[return-value]


def test_the_list_forms_of_truth_and_imu_hold_the_same_values_and_draws() -> None:
    a, b = _pair()
    u = np.array([0.02, -0.01, 0.05])
    for k in range(1, 30):
        a.step(0.01 * k, u)
        b.step(0.01 * k, u)
        truth = a.truth()
        assert b.truth_lists() == (truth.position.tolist(), truth.velocity.tolist(), truth.attitude.tolist(),
                                   truth.rates.tolist())
        imu = a.imu()
        assert b.imu_lists() == (imu.attitude.tolist(), imu.rates.tolist())
