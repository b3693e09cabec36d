"""Truth dynamics of the quadrotor and its IMU: the plant's pure core (no I/O, no clock).

Inner loops (eq. 6, Table I) are linear and propagated exactly under a zero-order-held command;
the horizontal translation is the nonlinear eq. 4 with altitude held by the autopilot
(f_T = m g / (cos phi cos theta)), integrated exactly for an acceleration that is linear between
substeps. Frames: world ENU, body FLU; ZYX Euler angles [roll phi, pitch theta, yaw psi].
Yaw is continuous (not wrapped to +-pi), so a linear estimator never sees a 2 pi jump.

Process noise is continuous white noise, held constant over each substep: angular acceleration of
spectral density cfg.attitude_noise_std (rad/s^2/sqrt(Hz)) on phi_ddot, theta_ddot and on the
yaw-rate derivative, and horizontal acceleration of density cfg.accel_noise_std (m/s^2/sqrt(Hz)).
A held sample therefore has std density / sqrt(dt), and the statistics of the truth do not depend
on the substep count. Every substep draws exactly 5 normals from `rng`, every imu() call exactly 6
from `imu_rng`, whatever the noise levels (paired Monte Carlo).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from common.config import PlantConfig
from common.errors import ConfigError
from common.model import N_STATE, PHI, PHI_DOT, PSI, PSI_DOT, THETA, THETA_DOT, X, X_DOT, Y, Y_DOT, discretize

log = logging.getLogger(__name__)

N_INNER = 6  # [phi, phi_dot, theta, theta_dot, psi, psi_dot]
DRAWS_PER_SUBSTEP = 5  # 3 angular accelerations, 2 horizontal accelerations
DRAWS_PER_IMU = 6  # 3 attitude, 3 rates
# Below this cos(phi) cos(theta) (tilt beyond about 80 deg) altitude hold is impossible: eq. 4 with
# f_T = m g / (cos phi cos theta) no longer describes a flying vehicle.
MIN_TILT_COSINE = 0.17
# Slack when rounding a requested time to whole substeps (s, relative to one substep).
_TIME_SLACK = 1e-6


@dataclass(frozen=True, slots=True)
class TruthOut:
    """True state. position m ENU; velocity m/s ENU; attitude rad [roll, pitch, yaw] (ZYX Euler,
    yaw continuous); rates rad/s, Euler-angle rates [roll, pitch, yaw]."""

    position: np.ndarray
    velocity: np.ndarray
    attitude: np.ndarray
    rates: np.ndarray


@dataclass(frozen=True, slots=True)
class ImuOut:
    """IMU reading: attitude rad [roll, pitch, yaw] (+ noise + bias); rates rad/s (+ noise)."""

    attitude: np.ndarray
    rates: np.ndarray


@dataclass(frozen=True, slots=True)
class _Chunk:
    """Precomputed propagation of m substeps under a held command.

    inner (6(m+1) x (9+3m)): stacked inner-loop states at substeps 0..m from [s0, u, w_ang]
    (row block 0 is s0 itself). vel_w, pos_w (m+1): weights of the accelerations at substeps 0..m
    in the velocity and position increments. vel_n, pos_n (m): weights of the held noise samples.
    """

    m: int
    inner: np.ndarray
    vel_w: np.ndarray
    pos_w: np.ndarray
    vel_n: np.ndarray
    pos_n: np.ndarray


def _inner_loop_model(cfg: PlantConfig) -> tuple[np.ndarray, np.ndarray]:
    """Continuous (A, [B G]) of the inner loops (eq. 6): inputs u (3) then angular noise w (3)."""
    v = cfg.vehicle
    A = np.zeros((N_INNER, N_INNER))
    BG = np.zeros((N_INNER, 6))
    # (6) phi_ddot = -a0 phi - a1 phi_dot + b0 u_phi (+ w)
    A[0, 1] = 1.0
    A[1, 0], A[1, 1] = -v.roll.a0, -v.roll.a1
    BG[1, 0], BG[1, 3] = v.roll.b0, 1.0
    # (6) theta_ddot = -a0 theta - a1 theta_dot + b0 u_theta (+ w)
    A[2, 3] = 1.0
    A[3, 2], A[3, 3] = -v.pitch.a0, -v.pitch.a1
    BG[3, 1], BG[3, 4] = v.pitch.b0, 1.0
    # (6) d(psi_dot)/dt = -a0 psi_dot + b0 u_psidot (+ w); psi integrates psi_dot
    A[4, 5] = 1.0
    A[5, 5] = -v.yaw_rate.a0
    BG[5, 2], BG[5, 5] = v.yaw_rate.b0, 1.0
    return A, BG


class PlantCore:
    """Truth dynamics and IMU of one vehicle.

    cfg: plant configuration; rng: process noise; imu_rng: IMU noise (default: a child spawned
    from rng, so the IMU never shifts the process-noise stream).
    """

    def __init__(self, cfg: PlantConfig, rng: np.random.Generator,
                 imu_rng: np.random.Generator | None = None) -> None:
        if not isinstance(cfg, PlantConfig):
            raise ConfigError(f"plant: cfg must be a PlantConfig, got {type(cfg).__name__}")
        if not isinstance(rng, np.random.Generator):
            raise ConfigError(f"plant: rng must be a numpy.random.Generator, got {type(rng).__name__}")
        if imu_rng is None:
            imu_rng = rng.spawn(1)[0]
        elif not isinstance(imu_rng, np.random.Generator):
            raise ConfigError(f"plant: imu_rng must be a numpy.random.Generator, got {type(imu_rng).__name__}")
        self._cfg = cfg
        self._rng = rng
        self._imu_rng = imu_rng
        self._g = cfg.vehicle.g
        self._dt = 1.0 / (cfg.rate_hz * cfg.substeps)
        self._substeps = cfg.substeps
        sqrt_dt = math.sqrt(self._dt)
        self._ang_scale = cfg.attitude_noise_std / sqrt_dt
        self._acc_scale = cfg.accel_noise_std / sqrt_dt
        A, BG = _inner_loop_model(cfg)
        self._Ad, BGd = discretize(A, BG, self._dt)
        self._Bd, self._Gd = BGd[:, :3], BGd[:, 3:]
        self._chunks: dict[int, _Chunk] = {}
        self._full = self._chunk(cfg.substeps)
        imu = cfg.imu
        self._imu_scale = np.array([imu.attitude_noise_std] * 3 + [imu.rate_noise_std] * 3)
        self._imu_bias = np.array([*imu.attitude_bias, 0.0, 0.0, 0.0])
        self._k = 0  # whole substeps since t = 0
        self._inner = np.zeros(N_INNER)
        self._pos = np.zeros(2, dtype=complex)  # [x + i y, x_dot + i y_dot]
        self._z = 0.0
        self.reset()

    def reset(self) -> None:
        """Back to t = 0: at rest, level, at cfg.initial_position with heading cfg.initial_yaw."""
        x, y, z = self._cfg.initial_position
        self._k = 0
        self._inner = np.zeros(N_INNER)
        self._inner[4] = self._cfg.initial_yaw
        self._pos = np.array([complex(x, y), 0.0])
        self._z = float(z)

    @property
    def t(self) -> float:
        """Time of the truth (s): a whole number of substeps."""
        return self._k * self._dt

    @property
    def substep(self) -> float:
        """Integration step (s)."""
        return self._dt

    def _chunk(self, m: int) -> _Chunk:
        chunk = self._chunks.get(m)
        if chunk is not None:
            return chunk
        Ad, Bd, Gd = self._Ad, self._Bd, self._Gd
        inner = np.zeros((N_INNER * (m + 1), N_INNER + 3 + 3 * m))
        power = np.eye(N_INNER)       # Ad^j
        power_sum = np.zeros((N_INNER, N_INNER))  # sum_{l<j} Ad^l
        powers = [power]
        for j in range(m + 1):
            rows = slice(N_INNER * j, N_INNER * (j + 1))
            inner[rows, :N_INNER] = power
            inner[rows, N_INNER:N_INNER + 3] = power_sum @ Bd
            # s_j = Ad^j s0 + sum_{l<j} Ad^l Bd u + sum_{i<j} Ad^(j-1-i) Gd w_i
            for i in range(j):
                col = N_INNER + 3 + 3 * i
                inner[rows, col:col + 3] = powers[j - 1 - i] @ Gd
            power_sum = power_sum + power
            power = Ad @ power
            powers.append(power)
        dt = self._dt
        # Acceleration linear on each substep [k, k+1]: v += dt (a_k + a_k+1) / 2,
        # p += dt v_k + dt^2 (a_k / 3 + a_k+1 / 6); summed over k, with v_k expanded.
        vel_w = np.zeros(m + 1)
        pos_w = np.zeros(m + 1)
        for k in range(m):
            remaining = m - 1 - k  # substeps after k+1 that carry this substep's velocity gain
            vel_w[k] += dt / 2
            vel_w[k + 1] += dt / 2
            pos_w[k] += dt * dt * (1 / 3 + remaining / 2)
            pos_w[k + 1] += dt * dt * (1 / 6 + remaining / 2)
        # Held noise sample on substep k: v += w dt, p += w dt^2 / 2 + w dt * dt * remaining.
        vel_n = np.full(m, dt)
        pos_n = np.array([dt * dt * (0.5 + (m - 1 - k)) for k in range(m)])
        chunk = _Chunk(m, inner, vel_w, pos_w, vel_n, pos_n)
        if len(self._chunks) < 4 * self._substeps + 8:
            self._chunks[m] = chunk
        return chunk

    def step(self, t_next: float, u: np.ndarray) -> None:
        """Advance the truth to t_next (s) in whole substeps, holding u = [u_phi rad, u_theta rad,
        u_psidot rad/s]. t_next is rounded down to a whole substep; it must not precede the plant time."""
        t_next = float(t_next)
        if not math.isfinite(t_next):
            raise ValueError(f"plant.step: t_next must be finite, got {t_next!r}")
        u = np.asarray(u, dtype=float)
        if u.shape != (3,):
            raise ValueError(f"plant.step: u must have shape (3,), got {u.shape}")
        if not np.isfinite(u).all():
            raise ValueError(f"plant.step: u must be finite, got {u.tolist()}")
        k_next = math.floor(t_next / self._dt + _TIME_SLACK)
        if k_next < self._k:
            raise ValueError(f"plant.step: t_next {t_next!r} s is before the plant time {self.t!r} s")
        n = k_next - self._k
        full = self._full
        while n >= full.m:
            self._advance(full, u)
            n -= full.m
        if n > 0:
            self._advance(self._chunk(n), u)

    def _advance(self, chunk: _Chunk, u: np.ndarray) -> None:
        m = chunk.m
        noise = self._rng.standard_normal((m, DRAWS_PER_SUBSTEP))
        z = np.empty(N_INNER + 3 + 3 * m)
        z[:N_INNER] = self._inner
        z[N_INNER:N_INNER + 3] = u
        z[N_INNER + 3:] = (noise[:, :3] * self._ang_scale).ravel()
        states = (chunk.inner @ z).reshape(m + 1, N_INNER)
        phi, theta, psi = states[:, 0], states[:, 2], states[:, 4]
        c_theta = np.cos(theta)
        if (np.cos(phi) * c_theta).min() < MIN_TILT_COSINE:
            raise ValueError("plant.step: tilt beyond 80 deg, the altitude-hold thrust of eq. 4 is undefined")
        # (4) with f_T = m g / (c phi c theta):
        #   x_ddot = g (tan theta c psi + tan phi / c theta s psi)
        #   y_ddot = g (tan theta s psi - tan phi / c theta c psi),
        # i.e. x_ddot + i y_ddot = g (tan theta - i tan phi / c theta) e^{i psi}.
        acc = self._g * (np.tan(theta) - 1j * (np.tan(phi) / c_theta)) * np.exp(1j * psi)
        w_acc = (noise[:, 3] + 1j * noise[:, 4]) * self._acc_scale
        p, v = self._pos
        T = m * self._dt
        self._pos[0] = p + T * v + chunk.pos_w @ acc + chunk.pos_n @ w_acc
        self._pos[1] = v + chunk.vel_w @ acc + chunk.vel_n @ w_acc
        self._inner = states[m].copy()
        self._k += m

    def truth(self) -> TruthOut:
        s = self._inner
        p, v = self._pos
        return TruthOut(
            position=np.array([p.real, p.imag, self._z]),
            velocity=np.array([v.real, v.imag, 0.0]),
            attitude=np.array([s[0], s[2], s[4]]),
            rates=np.array([s[1], s[3], s[5]]),
        )

    def model_state(self) -> np.ndarray:
        """The truth as the 10-state of common.model [phi, phi_dot, theta, theta_dot, psi, psi_dot,
        x, x_dot, y, y_dot] (rad, rad/s, m, m/s)."""
        s = self._inner
        p, v = self._pos
        x = np.empty(N_STATE)
        x[PHI], x[PHI_DOT], x[THETA], x[THETA_DOT], x[PSI], x[PSI_DOT] = s
        x[X], x[X_DOT], x[Y], x[Y_DOT] = p.real, v.real, p.imag, v.imag
        return x

    def imu(self) -> ImuOut:
        """Attitude with white noise (cfg.imu.attitude_noise_std) plus bias; rates with white noise."""
        s = self._inner
        reading = np.array([s[0], s[2], s[4], s[1], s[3], s[5]])
        reading += self._imu_rng.standard_normal(DRAWS_PER_IMU) * self._imu_scale + self._imu_bias
        return ImuOut(attitude=reading[:3], rates=reading[3:])
