"""The paper's estimation problem with the default (section VI-B) settings, shared by the estimator tests."""

from __future__ import annotations

import numpy as np

from uwbquad.common.config import EstimatorConfig
from uwbquad.common.model import discrete_model, measurement_matrix

CFG = EstimatorConfig()
H = 1.0 / CFG.rate_hz  # s
PHI, GAMMA = discrete_model(H)
C = measurement_matrix()
Q = np.diag(CFG.process_noise)
R = np.diag(CFG.measurement_noise)
X0 = np.array(CFG.initial_state)
P0 = CFG.p0 * np.eye(10)
HOVER_Y = np.array([0.0, 0.0, 0.0, 3.0, 3.0])  # vehicle level, heading 0, at (3, 3) m
