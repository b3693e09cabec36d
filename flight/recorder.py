"""Records one flight's time series from the bus, and the summary metrics of the paper (Table II).

A recorder is a bus subscriber like the dashboard: it works on the deterministic transport and on zenoh.
One row per estimate (the estimator runs at the UWB rate), with the latest truth, fix and command.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from uwbquad.common.bus.base import Bus
from uwbquad.common.keys import Topic
from uwbquad.common.messages import Command, Estimate, Setpoint, TruthState, UwbFix
from uwbquad.common.model import PSI, X, Y

# name: (unit, meaning). The columns of flight.csv, in order; README's table says the same.
COLUMN_DOCS: dict[str, tuple[str, str]] = {
    "t": ("s", "bus time of the estimate (the flight starts at 0)"),
    "true_x": ("m", "true position x (east), from the plant"),
    "true_y": ("m", "true position y (north)"),
    "true_z": ("m", "true altitude z (up)"),
    "true_psi": ("rad", "true yaw"),
    "est_x": ("m", "estimated x"),
    "est_y": ("m", "estimated y"),
    "est_psi": ("rad", "estimated yaw"),
    "fix_x": ("m", "latest UWB fix x (0 for a failed fix)"),
    "fix_y": ("m", "latest UWB fix y (0 for a failed fix)"),
    "fix_n_used": ("count", "anchors in the latest fix (0: failed fix)"),
    "ref_x": ("m", "setpoint x"),
    "ref_y": ("m", "setpoint y"),
    "ref_psi": ("rad", "setpoint yaw"),
    "u_phi": ("rad", "roll command"),
    "u_theta": ("rad", "pitch command"),
    "u_psidot": ("rad/s", "yaw-rate command"),
    "mcc_weight": ("1", "MCC weight L_k of eq. 13 (1 for the KF)"),
    "nis": ("1", "squared innovation norm, R^-1-weighted (MCC kernel) or S^-1-weighted (gated KF)"),
    "accepted": ("0/1", "1 if the update took the fix in"),
    "trace_p": ("mixed", "trace of the posterior covariance P (sum of rad^2, rad^2/s^2, m^2, m^2/s^2 terms)"),
}
COLUMNS = tuple(COLUMN_DOCS)
INTEGER_COLUMNS = frozenset(("fix_n_used", "accepted"))
TIME_DECIMALS = 6  # bus times are written to the microsecond: no 0.30000000000000004


@dataclass
class FlightRecorder:
    bus: Bus
    reference: tuple[float, float, float]
    rows: list[tuple[float, ...]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self._truth = [math.nan] * 4
        self._fix = [math.nan, math.nan, 0.0]
        self._u = [0.0, 0.0, 0.0]
        self._ref = list(self.reference)
        self.bus.subscribe(Topic.TRUTH, TruthState, self._on_truth)
        self.bus.subscribe(Topic.FIX, UwbFix, self._on_fix)
        self.bus.subscribe(Topic.CMD, Command, self._on_cmd)
        self.bus.subscribe(Topic.SETPOINT, Setpoint, self._on_setpoint)
        self.bus.subscribe(Topic.ESTIMATE, Estimate, self._on_estimate)

    def _on_truth(self, m: TruthState) -> None:
        self._truth = [m.position[0], m.position[1], m.position[2], m.attitude[2]]

    def _on_fix(self, m: UwbFix) -> None:
        self._fix = [m.position[0], m.position[1], float(m.n_used)]

    def _on_cmd(self, m: Command) -> None:
        self._u = m.u

    def _on_setpoint(self, m: Setpoint) -> None:
        self._ref = list(m.reference)

    def _on_estimate(self, m: Estimate) -> None:
        s = m.state
        self.rows.append((m.stamp, *self._truth, s[X], s[Y], s[PSI], *self._fix, *self._ref, *self._u,
                          m.mcc_weight, m.nis, float(m.accepted), m.trace_p))

    def array(self) -> np.ndarray:
        return np.array(self.rows, dtype=float).reshape(-1, len(COLUMNS))


def _cell(name: str, value: float) -> str | int | float:
    if name in INTEGER_COLUMNS and math.isfinite(value):
        return int(value)
    if name == "t":
        return round(value, TIME_DECIMALS)
    return value


def write_csv(data: np.ndarray, path: Path) -> None:
    """Flight rows as CSV with a header of COLUMNS (units in COLUMN_DOCS): counts as integers, times
    rounded to TIME_DECIMALS, other values as Python writes a float (exact round trip)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(COLUMNS)
        w.writerows([_cell(name, v) for name, v in zip(COLUMNS, row, strict=True)] for row in data.tolist())


def column(data: np.ndarray, name: str) -> np.ndarray:
    return data[:, COLUMNS.index(name)]


DIVERGED_ERROR = 10.0  # m: a flight whose true position strays this far from the reference diverged


def summarize(data: np.ndarray, t_from: float = 0.0) -> dict[str, Any]:
    """Flight metrics over rows with t >= t_from. MSEs are means over samples of the squared horizontal
    (x, y) distance, m^2; see docs/FIDELITY.md for why this reading of Table II."""
    rows = data[column(data, "t") >= t_from] if len(data) else data
    if len(rows) == 0:
        return {"samples": 0, "diverged": True, "reason": "no estimates recorded"}
    est = np.stack([column(rows, "est_x"), column(rows, "est_y")], axis=1)
    true = np.stack([column(rows, "true_x"), column(rows, "true_y")], axis=1)
    ref = np.stack([column(rows, "ref_x"), column(rows, "ref_y")], axis=1)
    ok_truth = np.all(np.isfinite(true), axis=1)
    true_err = np.linalg.norm(true - ref, axis=1)
    diverged = bool(np.any(~np.isfinite(est)) or np.any(true_err[ok_truth] > DIVERGED_ERROR))
    final = true[ok_truth][-1] - ref[ok_truth][-1] if ok_truth.any() else np.array([math.nan, math.nan])
    return {
        "samples": len(rows),
        "duration": float(column(rows, "t")[-1] - column(rows, "t")[0]),
        "mse_est_vs_ref": float(np.mean(np.sum((est - ref) ** 2, axis=1))),
        "mse_true_vs_ref": float(np.mean(np.sum((true[ok_truth] - ref[ok_truth]) ** 2, axis=1))),
        "rmse_est_vs_true": float(np.sqrt(np.mean(np.sum((est[ok_truth] - true[ok_truth]) ** 2, axis=1)))),
        "final_position_error": float(np.linalg.norm(final)),
        "mean_mcc_weight": float(np.mean(column(rows, "mcc_weight"))),
        "zero_fixes": int(np.sum(column(rows, "fix_n_used") == 0)),
        "diverged": diverged,
    }
