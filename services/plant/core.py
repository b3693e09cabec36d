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

import functools
import logging
import math
from dataclasses import dataclass

import numpy as np

from uwbquad.common.config import PlantConfig
from uwbquad.common.errors import ConfigError
from uwbquad.common.model import N_STATE, X_DOT, Y_DOT, VehicleParams, X, Y, discretize

log = logging.getLogger(__name__)

N_INNER = 6  # [phi, phi_dot, theta, theta_dot, psi, psi_dot]
DRAWS_PER_SUBSTEP = 5  # 3 angular accelerations, 2 horizontal accelerations
DRAWS_PER_IMU = 6  # 3 attitude, 3 rates
_IMU_ORDER = np.array([0, 2, 4, 1, 3, 5])
# The autopilot's own set-point limits (DJI Matrice 100: 35 deg tilt, 150 deg/s yaw rate): a
# command beyond them is clamped, as the N1 does, so no finite command can flip the vehicle.
AUTOPILOT_MAX_TILT = math.radians(35.0)       # rad, on u_phi and u_theta
AUTOPILOT_MAX_YAW_RATE = math.radians(150.0)  # rad/s, on u_psidot
_AUTOPILOT_LIMITS = np.array([AUTOPILOT_MAX_TILT, AUTOPILOT_MAX_TILT, AUTOPILOT_MAX_YAW_RATE])
# Below this cos(phi) cos(theta) (tilt beyond about 80 deg) altitude hold is impossible: eq. 4 with
# f_T = m g / (cos phi cos theta) no longer describes a flying vehicle.
MIN_TILT_COSINE = 0.17
# Slack when rounding a requested time to whole substeps (in substeps).
_TIME_SLACK = 1e-6


_LEVEL = np.zeros(3)  # the failsafe's input: level attitude, zero yaw rate
_LEVEL.flags.writeable = False


def _checked_input(where: str, u: object) -> np.ndarray:
    u = np.asarray(u, dtype=float)
    if u.shape != (3,):
        raise ValueError(f"{where}: u must have shape (3,), got {u.shape}")
    if not (math.isfinite(u[0]) and math.isfinite(u[1]) and math.isfinite(u[2])):
        raise ValueError(f"{where}: u must be finite, got {u.tolist()}")
    return u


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

    affine maps z = [s0 (6), trans0 (4), u (3), 1, raw noise (5 per substep)] to the stacked rows
    [theta_j, phi_j | theta_j, psi_j, psi_j - pi/2 (twice), psi_j + pi | s_m (6), trans_lin (4)]
    for substeps j = 0..m, where trans = [x, y, x_dot, y_dot] and trans_lin is its update without
    the attitude-driven acceleration; accel_w (2 x 2(m+1)) weighs the accelerations at substeps
    0..m (once for each of their two terms) into the [position, velocity] increments (g included).
    """

    m: int
    affine: np.ndarray
    accel_w: np.ndarray


def _inner_loop_model(v: VehicleParams) -> tuple[np.ndarray, np.ndarray]:
    """Continuous (A, [B G]) of the inner loops (eq. 6): inputs u (3) then angular noise w (3)."""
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


@functools.lru_cache(maxsize=256)
def _chunk(vehicle: VehicleParams, dt: float, attitude_noise_std: float, accel_noise_std: float,
           m: int) -> _Chunk:
    """Propagation of m substeps of dt (s); cached, so Monte Carlo plants share the matrices."""
    A, BG = _inner_loop_model(vehicle)
    Ad, BGd = discretize(A, BG, dt)
    Bd, Gd = BGd[:, :3], BGd[:, 3:]
    n1 = m + 1
    n_in = N_INNER + 4 + 3 + 1 + DRAWS_PER_SUBSTEP * m
    U, ONE, NOISE = N_INNER + 4, N_INNER + 7, N_INNER + 8
    ang_scale = attitude_noise_std / math.sqrt(dt)
    acc_scale = accel_noise_std / math.sqrt(dt)
    # Inner loop at substep j: s_j = Ad^j s0 + sum_{l<j} Ad^l Bd u + sum_{i<j} Ad^(j-1-i) Gd w_i.
    inner = np.zeros((n1, N_INNER, n_in))
    powers = [np.eye(N_INNER)]
    for _ in range(m):
        powers.append(Ad @ powers[-1])
    power_sum = np.zeros((N_INNER, N_INNER))
    for j in range(n1):
        inner[j, :, :N_INNER] = powers[j]
        inner[j, :, U:U + 3] = power_sum @ Bd
        for i in range(j):
            col = NOISE + DRAWS_PER_SUBSTEP * i
            inner[j, :, col:col + 3] = powers[j - 1 - i] @ Gd * ang_scale
        power_sum = power_sum + powers[j]
    # Translation without the attitude-driven acceleration: p += T v + held noise, v += noise.
    T = m * dt
    trans = np.zeros((4, n_in))
    for r in range(4):
        trans[r, N_INNER + r] = 1.0
    trans[0, N_INNER + 2] = trans[1, N_INNER + 3] = T
    for k in range(m):
        col = NOISE + DRAWS_PER_SUBSTEP * k + 3
        remaining = m - 1 - k  # substeps after this one that carry its velocity gain
        trans[0, col] = trans[1, col + 1] = dt * dt * (0.5 + remaining) * acc_scale
        trans[2, col] = trans[3, col + 1] = dt * acc_scale
    phi_rows, theta_rows, psi_rows = inner[:, 0, :], inner[:, 2, :], inner[:, 4, :]
    shift = np.zeros((n1, n_in))
    shift[:, ONE] = 1.0
    sin_rows = psi_rows - shift * (math.pi / 2)  # cos(psi - pi/2) = sin psi
    affine = np.vstack([
        theta_rows, phi_rows,                                    # -> tan
        theta_rows, psi_rows, sin_rows, sin_rows, psi_rows + shift * math.pi,  # -> cos
        inner[m], trans,
    ])
    # Acceleration linear on each substep [k, k+1]: v += dt (a_k + a_k+1) / 2,
    # p += dt v_k + dt^2 (a_k / 3 + a_k+1 / 6); summed over k with v_k expanded.
    accel_w = np.zeros((2, n1))
    for k in range(m):
        remaining = m - 1 - k
        accel_w[0, k] += dt * dt * (1 / 3 + remaining / 2)
        accel_w[0, k + 1] += dt * dt * (1 / 6 + remaining / 2)
        accel_w[1, k] += dt / 2
        accel_w[1, k + 1] += dt / 2
    # Both T and P terms of an axis share the weights: [w, w] over the flattened [T | P] row.
    accel_w = np.hstack([accel_w, accel_w]) * vehicle.g
    affine.flags.writeable = False
    accel_w.flags.writeable = False
    return _Chunk(m, affine, accel_w)


class PlantCore:
    """Truth dynamics and IMU of one vehicle, and the autopilot's command failsafe.

    cfg: plant configuration; rng: process noise; imu_rng: IMU noise (default: a child spawned
    from rng, so the IMU never shifts the process-noise stream); t0: start time (s, bus clock).

    step(t, u) advances under a given u. command(t, u) and advance(t) are the autopilot's view: it
    holds the latest command (zero-order hold) and, like the DJI SDK when its control stream stops,
    applies level attitude and zero yaw rate (u = 0) once no command has come for cfg.cmd_timeout
    (s), until commands resume. The hold starts at t0 with u = 0.
    """

    def __init__(self, cfg: PlantConfig, rng: np.random.Generator,
                 imu_rng: np.random.Generator | None = None, t0: float = 0.0) -> None:
        if not isinstance(cfg, PlantConfig):
            raise ConfigError(f"plant: cfg must be a PlantConfig, got {type(cfg).__name__}")
        if not isinstance(rng, np.random.Generator):
            raise ConfigError(f"plant: rng must be a numpy.random.Generator, got {type(rng).__name__}")
        if imu_rng is None:
            imu_rng = rng.spawn(1)[0]
        elif not isinstance(imu_rng, np.random.Generator):
            raise ConfigError(f"plant: imu_rng must be a numpy.random.Generator, got {type(imu_rng).__name__}")
        t0 = float(t0)
        if not math.isfinite(t0):
            raise ConfigError(f"plant: t0 must be finite, got {t0!r}")
        self._cfg = cfg
        self._t0 = t0
        self._rng = rng
        self._imu_rng = imu_rng
        self._dt = 1.0 / (cfg.rate_hz * cfg.substeps)
        self._full = self._chunk(cfg.substeps)
        imu = cfg.imu
        self._imu_scale = np.array([imu.attitude_noise_std] * 3 + [imu.rate_noise_std] * 3)
        self._imu_bias = np.array([*imu.attitude_bias, 0.0, 0.0, 0.0])
        self._buffers: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # per chunk size: z, terms
        # [phi, phi_dot, theta, theta_dot, psi, psi_dot, x, y, x_dot, y_dot]
        self._state = np.zeros(N_INNER + 4)
        self._z = 0.0
        self._k = 0  # whole substeps since t0
        self._held = _LEVEL
        self._cmd_time = t0
        self._failsafe = False
        self.reset()

    def reset(self, t0: float | None = None) -> None:
        """Back to time t0 (default: the constructor's): at rest, level, at cfg.initial_position
        with heading cfg.initial_yaw. The random streams continue."""
        if t0 is not None:
            t0 = float(t0)
            if not math.isfinite(t0):
                raise ConfigError(f"plant: t0 must be finite, got {t0!r}")
            self._t0 = t0
        x, y, z = self._cfg.initial_position
        self._state = np.zeros(N_INNER + 4)
        self._state[4] = self._cfg.initial_yaw
        self._state[6:8] = x, y
        self._z = float(z)
        self._k = 0
        self._held = _LEVEL
        self._cmd_time = self._t0
        self._failsafe = False

    def resume(self, position: np.ndarray, velocity: np.ndarray, attitude: np.ndarray, rates: np.ndarray) -> None:
        """Continue from a published truth instead of the initial rest (a restarted plant): position m
        ENU, velocity m/s ENU (z ignored: altitude is held), attitude rad [roll, pitch, yaw], rates
        rad/s (Euler-angle rates), taken to hold at the current time t. The held command stays level
        until a command comes."""
        values = [np.asarray(v, dtype=float) for v in (position, velocity, attitude, rates)]
        if any(v.shape != (3,) or not np.isfinite(v).all() for v in values):
            raise ConfigError("plant.resume: position, velocity, attitude and rates must be 3 finite numbers each")
        p, v, a, r = values
        self._state = np.array([a[0], r[0], a[1], r[1], a[2], r[2], p[0], p[1], v[0], v[1]])
        self._z = float(p[2])

    @property
    def failsafe(self) -> bool:
        """The last advance() applied the failsafe (no command for more than cfg.cmd_timeout)."""
        return self._failsafe

    @property
    def held_command(self) -> np.ndarray:
        """The latest command [u_phi rad, u_theta rad, u_psidot rad/s] (zeros before the first)."""
        return self._held.copy()

    def command(self, t: float, u: np.ndarray) -> None:
        """A command u = [u_phi rad, u_theta rad, u_psidot rad/s] received at time t (s); held by
        advance() until the next one."""
        t = float(t)
        if not math.isfinite(t):
            raise ValueError(f"plant.command: t must be finite, got {t!r}")
        # A copy: advance() applies it unchecked, so the caller's array must not change it later.
        self._held = _checked_input("plant.command", np.array(u, dtype=float))
        self._cmd_time = t
        if self._failsafe:
            log.info("commands resumed at t = %.2f s", t)
            self._failsafe = False

    def advance(self, t_next: float) -> np.ndarray:
        """step() to t_next (s) under the held command, or under u = 0 when the last command is more
        than cfg.cmd_timeout old at t_next; returns the u applied."""
        age = float(t_next) - self._cmd_time
        if not self._failsafe and age > self._cfg.cmd_timeout:
            log.warning("no command for %.1f s: levelling off", age)
            self._failsafe = True
        u = _LEVEL if self._failsafe else self._held
        self._step(t_next, u)  # both checked already (command(), _LEVEL)
        return u.copy()

    @property
    def t(self) -> float:
        """Time of the truth (s): t0 plus a whole number of substeps."""
        return self._t0 + self._k * self._dt

    @property
    def substep(self) -> float:
        """Integration step (s)."""
        return self._dt

    def _chunk(self, m: int) -> _Chunk:
        cfg = self._cfg
        return _chunk(cfg.vehicle, self._dt, cfg.attitude_noise_std, cfg.accel_noise_std, m)

    def step(self, t_next: float, u: np.ndarray) -> None:
        """Advance the truth to t_next (s) in whole substeps, holding u = [u_phi rad, u_theta rad,
        u_psidot rad/s] (clamped to the autopilot's limits). t_next is rounded down to a whole
        substep; it must not precede the plant time."""
        self._step(t_next, _checked_input("plant.step", u))

    def _step(self, t_next: float, u: np.ndarray) -> None:
        """step() with u checked (shape (3,), finite)."""
        t_next = float(t_next)
        if not math.isfinite(t_next):
            raise ValueError(f"plant.step: t_next must be finite, got {t_next!r}")
        if (abs(u[0]) > AUTOPILOT_MAX_TILT or abs(u[1]) > AUTOPILOT_MAX_TILT
                or abs(u[2]) > AUTOPILOT_MAX_YAW_RATE):
            u = np.minimum(np.maximum(u, -_AUTOPILOT_LIMITS), _AUTOPILOT_LIMITS)
        k_next = math.floor((t_next - self._t0) / self._dt + _TIME_SLACK)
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
        # The same float operations as the plain form (z = [s0, u, 1, noise]; out = affine z; ...),
        # in preallocated buffers: at 100 Hz this is an eighth of a flight, most of it numpy call overhead.
        m = chunk.m
        n1 = m + 1
        bufs = self._buffers.get(m)
        if bufs is None:
            bufs = self._buffers[m] = (np.empty(N_INNER + 8 + DRAWS_PER_SUBSTEP * m), np.empty(4 * n1))
        z, terms = bufs
        z[:N_INNER + 4] = self._state
        z[N_INNER + 4:N_INNER + 7] = u
        z[N_INNER + 7] = 1.0
        self._rng.standard_normal(out=z[N_INNER + 8:])
        out = chunk.affine @ z
        tp = np.tan(out[:2 * n1])               # tan theta_j, tan phi_j
        cosines = np.cos(out[2 * n1:7 * n1])    # cos theta_j, cos psi_j, sin psi_j (twice), -cos psi_j
        tp[n1:] /= cosines[:n1]                 # [T, P] = [tan theta, tan phi / cos theta]
        # (4) with f_T = m g / (c phi c theta):
        #   x_ddot = g (T c psi + P s psi),  y_ddot = g (T s psi - P c psi)
        terms[:2 * n1] = tp
        terms[2 * n1:] = tp
        np.multiply(terms, cosines[n1:], out=terms)  # [axis, T or P term, substep], flattened
        new = out[7 * n1:]
        new[N_INNER:] += (chunk.accel_w @ terms.reshape(2, 2 * n1).T).ravel()  # [x, y, x_dot, y_dot]
        roll_cos = math.cos(new[0])
        if roll_cos * math.cos(new[2]) < MIN_TILT_COSINE or roll_cos <= 0.0:
            raise ValueError(
                f"plant.step: tilt beyond 80 deg (roll {new[0]:.3f}, pitch {new[2]:.3f} rad): "
                "the altitude-hold thrust of eq. 4 is undefined")
        self._state = new
        self._k += m

    def truth(self) -> TruthOut:
        phi, phi_dot, theta, theta_dot, psi, psi_dot, x, y, x_dot, y_dot = self._state.tolist()
        return TruthOut(
            position=np.array([x, y, self._z]),
            velocity=np.array([x_dot, y_dot, 0.0]),
            attitude=np.array([phi, theta, psi]),
            rates=np.array([phi_dot, theta_dot, psi_dot]),
        )

    def model_state(self) -> np.ndarray:
        """The truth as the 10-state of common.model [phi, phi_dot, theta, theta_dot, psi, psi_dot,
        x, x_dot, y, y_dot] (rad, rad/s, m, m/s)."""
        s = self._state
        x = np.empty(N_STATE)
        x[:N_INNER] = s[:N_INNER]
        x[X], x[Y], x[X_DOT], x[Y_DOT] = s[6:10]
        return x

    def truth_lists(self) -> tuple[list[float], list[float], list[float], list[float]]:
        """truth() as Python lists (position, velocity, attitude, rates), the form messages carry:
        at 100 Hz, four arrays made only to be turned back into lists cost 4 % of a flight."""
        phi, phi_dot, theta, theta_dot, psi, psi_dot, x, y, x_dot, y_dot = self._state.tolist()
        return [x, y, self._z], [x_dot, y_dot, 0.0], [phi, theta, psi], [phi_dot, theta_dot, psi_dot]

    def _imu_reading(self) -> np.ndarray:
        reading = self._state.take(_IMU_ORDER)  # [phi, theta, psi, phi_dot, theta_dot, psi_dot]
        reading += self._imu_rng.standard_normal(DRAWS_PER_IMU) * self._imu_scale + self._imu_bias
        return reading

    def imu(self) -> ImuOut:
        """Attitude with white noise (cfg.imu.attitude_noise_std) plus bias; rates with white noise."""
        reading = self._imu_reading()
        return ImuOut(attitude=reading[:3], rates=reading[3:])

    def imu_lists(self) -> tuple[list[float], list[float]]:
        """imu() as Python lists (attitude, rates): the same draws and values."""
        r = self._imu_reading().tolist()
        return r[:3], r[3:]
