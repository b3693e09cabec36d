"""Configuration of every service and of the whole stack, with defaults that reproduce the paper's
section VI-B experiment in SI units (see docs/FIDELITY.md for each conversion and choice), except the
estimator kind: the stack flies the robust range estimator "range_mcc" (docs/RANGE_FILTER.md, measured
by `bench nlos`); bench paper sets the paper's kinds explicitly.

Load from JSON or TOML with `load_config(path)` or from a mapping with `from_dict(StackConfig, data)`:
unknown keys, wrong types, wrong lengths and impossible values raise ConfigError naming the field.
"""

from __future__ import annotations

import itertools
import json
import math
import tomllib
import types
import typing
from collections.abc import Iterable, Sequence
from dataclasses import MISSING, dataclass, field, fields, is_dataclass, replace
from enum import StrEnum
from pathlib import Path
from typing import Any, TypeVar

from uwbquad.common.constraints import (
    BUNDLE_WINDOW,
    CLOCK_SKEW,
    COUNT,
    FALSE_ALARM,
    FINITE,
    HEALTH_PERIOD,
    KERNEL_EFFICIENCY,
    LINK_DELAY,
    LINK_JITTER,
    LINK_LOSS,
    LQR_INPUT_WEIGHT,
    LQR_WEIGHT,
    MAX_ANCHORS,
    MAX_VEHICLES,
    MIN_VEHICLE_SPACING,
    NLOS_BIAS,
    NLOS_DROPOUT,
    NLOS_SPREAD,
    NOISE_STD,
    NON_NEGATIVE,
    OPEN_PROBABILITY,
    POSITIVE,
    PROBABILITY,
    PROCESS_VARIANCE,
    RATE,
    SIGMA,
    SLOT_PERIOD,
    START_ALTITUDE,
    SUBSTEPS,
    TILT_LIMIT,
    TIMEOUT,
    VARIANCE,
    VEHICLES,
    WINDOW,
    YAW_RATE_LIMIT,
)
from uwbquad.common.errors import ConfigError
from uwbquad.common.keys import Keys, Topic
from uwbquad.common.model import VehicleParams, X, Y
from uwbquad.common.vocabulary import (
    ControllerForm,
    Eq13Denominator,
    EstimatorKind,
    FixMode,
    NodeName,
    RangeMotion,
    RangingSchedule,
    UwbMode,
    choices,
)

T = TypeVar("T")


def _member(path: str, enum: type[StrEnum], value: object) -> None:
    if value not in set(enum):
        raise ConfigError(f"{path} must be one of {choices(enum)}, got {value!r}")


@dataclass(frozen=True)
class AnchorConfig:
    """One UWB anchor: integer id and position (m, ENU)."""

    id: int
    position: tuple[float, float, float]

    def __post_init__(self) -> None:
        FINITE.check_all(f"anchor {self.id}.position", self.position)


def _default_anchors() -> tuple[AnchorConfig, ...]:
    # Six anchors around a 6 m x 6 m room at mixed heights (a non-coplanar set allows a 3D fix).
    return (
        AnchorConfig(0, (0.0, 0.0, 2.5)),
        AnchorConfig(1, (6.0, 0.0, 0.4)),
        AnchorConfig(2, (6.0, 6.0, 2.5)),
        AnchorConfig(3, (0.0, 6.0, 0.4)),
        AnchorConfig(4, (3.0, -0.5, 1.6)),
        AnchorConfig(5, (3.0, 6.5, 1.2)),
    )


@dataclass(frozen=True)
class OcclusionEvent:
    """At time t (s) set anchor `anchor_id` occluded (or clear it)."""

    t: float
    anchor_id: int
    occluded: bool = True

    def __post_init__(self) -> None:
        NON_NEGATIVE.check("occlusion event t", self.t)


# A fix's residual RMS is about the ranging noise: a residual limit below 3 noise stds fails good fixes.
RESIDUAL_NOISE_RATIO = 3.0


@dataclass(frozen=True)
class UwbConfig:
    anchors: tuple[AnchorConfig, ...] = field(default_factory=_default_anchors)
    rate_hz: float = 20.0                  # Pozyx positioning rate
    range_noise_std: float = 0.05          # m, line-of-sight two-way-ranging noise
    range_dropout: float = 0.01            # probability a LOS range is missing
    nlos_bias: float = 0.6                 # m, positive excess path when occluded
    nlos_spread: float = 0.3               # m, extra std when occluded
    nlos_dropout: float = 0.3              # extra probability an occluded range is missing
    nlos_heavy_tail: bool = False          # Student-t (3 dof) excess instead of Gaussian
    occluded: tuple[int, ...] = ()         # anchors occluded from t = 0
    occlusion_schedule: tuple[OcclusionEvent, ...] = (OcclusionEvent(27.0, 2),)
    fix_mode: FixMode = FixMode.THREE_D    # "3d", or "2.5d" with the altitude known
    known_altitude: float = 1.0            # m, used by the 2.5d fix
    fix_fail_prob: float = 0.03            # probability the firmware misses a fix (late computation)
    zero_on_failure: bool = True           # Pozyx publishes a failed fix as (0, 0, 0)
    median_window: int = 0                 # moving median over the last k fixes; 0 = off (paper: 5)
    max_residual: float = 1.0              # m, a fix whose residual RMS exceeds this failed
    schedule: RangingSchedule = RangingSchedule.ALL  # two-way: "all" anchors per round, or one per "slot"
    slot_time: float = 0.0                 # s per slot of the "slot" schedule; 0: 1/rate_hz shared by the anchors
    # TDoA (services/uwb/tdoa.py): anchors transmit in turn, one per slot_period; the tag measures d_j - d_i.
    mode: UwbMode = UwbMode.TWR            # "twr" (two-way ranging) or "tdoa"
    tdoa_clock_offset_std: float = 0.0     # m, std of each anchor's constant synchronisation error (drawn once)
    tdoa_clock_skew: float = 0.0           # ppm, the tag's clock rate error over each slot interval

    def __post_init__(self) -> None:
        if not 1 <= len(self.anchors) <= MAX_ANCHORS:
            raise ConfigError(f"uwb.anchors must list 1 to {MAX_ANCHORS} anchors, got {len(self.anchors)}")
        ids = [a.id for a in self.anchors]
        if len(set(ids)) != len(ids):
            raise ConfigError(f"uwb.anchors has duplicate ids {ids}")
        RATE.check("uwb.rate_hz", self.rate_hz)
        NOISE_STD.check("uwb.range_noise_std", self.range_noise_std)
        PROBABILITY.check("uwb.range_dropout", self.range_dropout)
        NLOS_BIAS.check("uwb.nlos_bias", self.nlos_bias)
        NLOS_SPREAD.check("uwb.nlos_spread", self.nlos_spread)
        NLOS_DROPOUT.check("uwb.nlos_dropout", self.nlos_dropout)
        PROBABILITY.check("uwb.fix_fail_prob", self.fix_fail_prob)
        POSITIVE.check("uwb.max_residual", self.max_residual)
        if self.max_residual < RESIDUAL_NOISE_RATIO * self.range_noise_std:
            raise ConfigError(
                f"uwb.max_residual ({self.max_residual:g} m) must be at least {RESIDUAL_NOISE_RATIO:g} x "
                f"uwb.range_noise_std ({self.range_noise_std:g} m), or line-of-sight fixes fail")
        _member("uwb.fix_mode", FixMode, self.fix_mode)
        WINDOW.check("uwb.median_window", self.median_window)
        _member("uwb.schedule", RangingSchedule, self.schedule)
        NON_NEGATIVE.check("uwb.slot_time", self.slot_time)
        _member("uwb.mode", UwbMode, self.mode)
        if self.slotted:
            SLOT_PERIOD.check("uwb.slot_period (uwb.slot_time, or 1 / (uwb.rate_hz x anchors) when 0)",
                              self.slot_period)
        NOISE_STD.check("uwb.tdoa_clock_offset_std", self.tdoa_clock_offset_std)
        CLOCK_SKEW.check("uwb.tdoa_clock_skew", self.tdoa_clock_skew)
        for a in self.occluded:
            if a not in ids:
                raise ConfigError(f"uwb.occluded names anchor {a}, which is not among {ids}")
        for ev in self.occlusion_schedule:
            if ev.anchor_id not in ids:
                raise ConfigError(f"uwb.occlusion_schedule names anchor {ev.anchor_id}, not among {ids}")

    @property
    def slot_period(self) -> float:
        """s between two ranges of the "slot" schedule (and two transmissions in TDoA mode): slot_time,
        or 1/rate_hz over the anchors when 0 (a cycle through every anchor then lasts one round, and the
        fix keeps the round's rate)."""
        return self.slot_time if self.slot_time > 0 else 1.0 / (self.rate_hz * len(self.anchors))

    @property
    def slotted(self) -> bool:
        """Whether the anchors range (or transmit) one per slot_period: TDoA, or the "slot" schedule."""
        return self.mode == UwbMode.TDOA or self.schedule == RangingSchedule.SLOT

    @property
    def fix_rate_hz(self) -> float:
        """Hz of fixes: rate_hz, or one per cycle of the anchors, 1 / (anchors x slot_period), when slotted."""
        return 1.0 / (len(self.anchors) * self.slot_period) if self.slotted else self.rate_hz


@dataclass(frozen=True)
class ImuConfig:
    attitude_noise_std: float = 0.005      # rad, white noise on roll, pitch, yaw
    rate_noise_std: float = 0.01           # rad/s
    attitude_bias: tuple[float, float, float] = (0.0, 0.0, 0.0)  # rad

    def __post_init__(self) -> None:
        NOISE_STD.check("imu.attitude_noise_std", self.attitude_noise_std)
        NOISE_STD.check("imu.rate_noise_std", self.rate_noise_std)
        FINITE.check_all("imu.attitude_bias", self.attitude_bias)


@dataclass(frozen=True)
class PlantConfig:
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    initial_position: tuple[float, float, float] = (3.0, 3.0, 1.0)  # m ENU (paper x0: x 3, y 3)
    initial_yaw: float = 0.0               # rad
    rate_hz: float = 100.0                 # truth and IMU publication rate
    substeps: int = 10                     # integration steps per publication (10 -> 1 kHz)
    accel_noise_std: float = 0.05          # m/s^2/sqrt(Hz), white horizontal disturbance (air, thrust ripple)
    attitude_noise_std: float = 0.02       # rad/s^2/sqrt(Hz), white angular-acceleration noise
    imu: ImuConfig = field(default_factory=ImuConfig)
    cmd_timeout: float = 1.0               # s without a command before the autopilot levels off (u = 0)

    def __post_init__(self) -> None:
        TIMEOUT.check("plant.cmd_timeout", self.cmd_timeout)
        FINITE.check_all("plant.initial_position", self.initial_position)
        FINITE.check("plant.initial_yaw", self.initial_yaw)
        RATE.check("plant.rate_hz", self.rate_hz)
        SUBSTEPS.check("plant.substeps", self.substeps)
        NOISE_STD.check("plant.accel_noise_std", self.accel_noise_std)
        NOISE_STD.check("plant.attitude_noise_std", self.attitude_noise_std)


PAPER_PROCESS_NOISE = (1.0, 1.0, 1.0, 1.0, 5.0, 2.0, 5.0, 2.0, 5.0, 2.0)
# The gated KF's own Q: 1e-4 x the paper's, by the rule of docs/FIDELITY.md (gated KF).
GATED_PROCESS_NOISE = (1e-4, 1e-4, 1e-4, 1e-4, 5e-4, 2e-4, 5e-4, 2e-4, 5e-4, 2e-4)


@dataclass(frozen=True)
class EstimatorConfig:
    kind: EstimatorKind = EstimatorKind.RANGE_MCC  # the stack's; bench paper flies the paper's kf and mcc_kf
    sigma: float = 3.0                     # MCC kernel size on the R^-1-weighted innovation norm
    mcc_denominator: Eq13Denominator = Eq13Denominator.IZANLOO
    rate_hz: float = 20.0                  # one predict+update per UWB fix (h = 0.05 s)
    process_noise: tuple[float, ...] = PAPER_PROCESS_NOISE  # diag Q, SI, per step
    r_xy: float = 500e-6                   # m^2: the paper's 500 read as mm^2
    r_attitude: float = (math.pi / 180.0) ** 2  # rad^2: the paper's 1 read as deg^2 (phi, theta, psi)
    p0: float = 4.0                        # P0 = p0 I
    initial_state: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 3.0, 0.0, 3.0, 0.0)
    gate_probability: float = 0.997        # chi-square gate of the gated KF
    gated_process_noise: tuple[float, ...] = GATED_PROCESS_NOISE  # diag Q of the gated KF, SI, per step
    mcc_product_norm: bool = False         # eq. 13's ||v||_A read as ||A v|| (the paper's notation), not sqrt(v'Av)
    init_from_first_fix: bool = True       # start (and restart after reset) at two agreeing real fixes
    relock_after: int = 40                 # MCC-KF steps with L_k < 1e-3, then re-initialise at a validated fix; 0 off
    position_timeout: float = 0.25         # s with no real fix (failed fixes only, no anchors): position lost; 0 off
    weight_timeout: float = 1.0            # s of real fixes all weighted or gated out: position lost; 0 off
    # The range estimator (kind "range_mcc"; docs/RANGE_FILTER.md): each range fused at its stamp.
    range_dim: int = 2                     # 2: x, y at range_altitude; 3: x, y, z
    range_altitude: float = 1.0            # m, the tag's altitude in 2D (the plant holds its start altitude)
    range_std: float = 0.05                # m, line-of-sight range noise (uwb.range_noise_std)
    range_motion: RangeMotion = RangeMotion.HOVER  # "hover" (eq. 4 with the IMU attitude) or "constant_velocity"
    range_accel_noise: float = 0.5         # m/s^2/sqrt(Hz), white acceleration of the constant-velocity model
    range_hover_accel_noise: float = 0.1   # m/s^2/sqrt(Hz), what the hover model's input leaves unexplained
    range_kernel_efficiency: float = 0.95  # Gaussian efficiency that sets the kernel size (1: no kernel)
    range_gate_prob: float = 1e-4          # false-rejection probability of the chi-square gate (0: no gate)
    range_estimate_biases: bool = True     # a bias state per anchor
    # m, std of each anchor's bias before any range: a calibrated line-of-sight link is nearly unbiased;
    # uncalibrated radios (antenna delays) read 0.1 to 0.3 m long per link, and want 0.3 (flight/replay.py).
    range_bias_prior_std: float = 0.02

    def __post_init__(self) -> None:
        _member("estimator.kind", EstimatorKind, self.kind)
        _member("estimator.mcc_denominator", Eq13Denominator, self.mcc_denominator)
        SIGMA.check("estimator.sigma", self.sigma)
        RATE.check("estimator.rate_hz", self.rate_hz)
        if len(self.process_noise) != 10:
            raise ConfigError(f"estimator.process_noise must have 10 entries, got {len(self.process_noise)}")
        PROCESS_VARIANCE.check_all("estimator.process_noise", self.process_noise)
        if len(self.gated_process_noise) != 10:
            raise ConfigError(
                f"estimator.gated_process_noise must have 10 entries, got {len(self.gated_process_noise)}")
        PROCESS_VARIANCE.check_all("estimator.gated_process_noise", self.gated_process_noise)
        VARIANCE.check("estimator.r_xy", self.r_xy)
        VARIANCE.check("estimator.r_attitude", self.r_attitude)
        VARIANCE.check("estimator.p0", self.p0)
        if len(self.initial_state) != 10:
            raise ConfigError(f"estimator.initial_state must have 10 entries, got {len(self.initial_state)}")
        FINITE.check_all("estimator.initial_state", self.initial_state)
        COUNT.check("estimator.relock_after", self.relock_after)
        NON_NEGATIVE.check("estimator.position_timeout", self.position_timeout)
        NON_NEGATIVE.check("estimator.weight_timeout", self.weight_timeout)
        OPEN_PROBABILITY.check("estimator.gate_probability", self.gate_probability)
        if self.range_dim not in (2, 3):
            raise ConfigError(f"estimator.range_dim must be 2 or 3, got {self.range_dim!r}")
        FINITE.check("estimator.range_altitude", self.range_altitude)
        POSITIVE.check("estimator.range_std", self.range_std)
        POSITIVE.check("estimator.range_accel_noise", self.range_accel_noise)
        POSITIVE.check("estimator.range_hover_accel_noise", self.range_hover_accel_noise)
        _member("estimator.range_motion", RangeMotion, self.range_motion)
        KERNEL_EFFICIENCY.check("estimator.range_kernel_efficiency", self.range_kernel_efficiency)
        FALSE_ALARM.check("estimator.range_gate_prob", self.range_gate_prob)
        POSITIVE.check("estimator.range_bias_prior_std", self.range_bias_prior_std)

    @property
    def measurement_noise(self) -> tuple[float, float, float, float, float]:
        """diag R over [phi, theta, psi, x, y]."""
        return (self.r_attitude, self.r_attitude, self.r_attitude, self.r_xy, self.r_xy)


DEFAULT_U_MAX = (0.1, 0.1, 2.0)  # rad, rad, rad/s: the controller's saturation, applied again where cmd acts
PAPER_STATE_WEIGHTS = (1e-5, 1e-3, 1e-5, 1e-3, 1e-3, 1e-3, 1e-3, 1e-3, 1e-3, 1e-3)


@dataclass(frozen=True)
class ControllerConfig:
    rate_hz: float = 20.0
    q_state: tuple[float, ...] = PAPER_STATE_WEIGHTS          # diag of Q on the 10 states (eq. 18)
    q_integral: tuple[float, float, float] = (1e-4, 1e-4, 1e-4)  # not in the paper: chosen by sweep
    r_input: tuple[float, float, float] = (10.0, 10.0, 1.0)   # diag R (eq. 18)
    u_max: tuple[float, float, float] = DEFAULT_U_MAX         # rad, rad, rad/s
    anti_windup: bool = True                                  # off reproduces the paper (bench paper sets it)
    form: ControllerForm = ControllerForm.DEVIATION           # how eq. 17 is read
    prior_estimate: bool = False                              # eq. 17 on x_{k|k-1} (eq. 11), not x_{k|k}
    reference: tuple[float, float, float] = (2.0, 4.0, 0.0)   # x m, y m, psi rad
    # Position failsafe (services/controller/service.py): after a loss the integrator is held until
    # the estimate is back within recovery_error of the reference, for at most recovery_time.
    recovery_error: float = 0.1                               # m
    recovery_time: float = 3.0                                # s

    def __post_init__(self) -> None:
        RATE.check("controller.rate_hz", self.rate_hz)
        POSITIVE.check("controller.recovery_error", self.recovery_error)
        NON_NEGATIVE.check("controller.recovery_time", self.recovery_time)
        if len(self.q_state) != 10:
            raise ConfigError(f"controller.q_state must have 10 entries, got {len(self.q_state)}")
        LQR_WEIGHT.check_all("controller.q_state", self.q_state)
        LQR_WEIGHT.check_all("controller.q_integral", self.q_integral)
        LQR_INPUT_WEIGHT.check_all("controller.r_input", self.r_input)
        TILT_LIMIT.check_all("controller.u_max", self.u_max[:2])
        YAW_RATE_LIMIT.check("controller.u_max[2]", self.u_max[2])
        FINITE.check_all("controller.reference", self.reference)
        _member("controller.form", ControllerForm, self.form)


# Topics a link may name: every topic of messages (ALIVE holds liveliness tokens, which no link delays).
LINK_TOPICS = frozenset(t.value for t in Topic if t is not Topic.ALIVE)
CONTROL_PREFIX = "control/"


def is_control_topic(topic: str) -> bool:
    """Whether `topic` (a Topic value) carries commands (control/*): never subject to link emulation."""
    return topic.startswith(CONTROL_PREFIX)


@dataclass(frozen=True)
class LinkConfig:
    """Emulated link of one service's subscription to one topic (Topic value, e.g. "uwb/fix")."""

    service: str
    topic: str
    delay: float = 0.0     # s
    jitter: float = 0.0    # s, std of a Gaussian added to the delay, truncated at 0
    loss: float = 0.0      # probability

    def __post_init__(self) -> None:
        name = f"link {self.service}<-{self.topic}"
        _member(f"{name}: service", NodeName, self.service)
        # Refused here, at load, rather than by the bus of a service once the stack runs.
        if self.topic not in LINK_TOPICS:
            raise ConfigError(f"{name}: topic must be one of {sorted(LINK_TOPICS)}, got {self.topic!r}")
        if is_control_topic(self.topic):
            raise ConfigError(f"{name}: control topics (control/*) are never emulated: a lossy one "
                              "would lose the command that undoes it")
        LINK_DELAY.check(f"{name}.delay", self.delay)
        LINK_JITTER.check(f"{name}.jitter", self.jitter)
        LINK_LOSS.check(f"{name}.loss", self.loss)


@dataclass(frozen=True)
class BusConfig:
    max_future: float = 1.0     # s: a stamp further ahead of the receiver's clock is rejected
    max_age: float = 10.0       # s: a stamp older than this is rejected
    health_period: float = 1.0  # s between ServiceHealth publications
    # A fleet process puts each topic's messages as bundles (common/bus/bundle.py), gathered over at
    # most bundle_window s (0: one pass of its thread); off: one put per message, on each vehicle's key
    # (for foreign subscribers to those keys).
    bundle: bool = True
    bundle_window: float = 0.005

    def __post_init__(self) -> None:
        POSITIVE.check("bus.max_future", self.max_future)
        POSITIVE.check("bus.max_age", self.max_age)
        HEALTH_PERIOD.check("bus.health_period", self.health_period)
        BUNDLE_WINDOW.check("bus.bundle_window", self.bundle_window)


@dataclass(frozen=True)
class RoomConfig:
    """The horizontal box (m, ENU) that setpoints and the reference must lie in. Left empty, x and y
    are the anchors' bounding box grown by `margin` m (as the dashboard draws the room)."""

    x: tuple[float, ...] = ()   # (min, max) m, or empty
    y: tuple[float, ...] = ()   # (min, max) m, or empty
    margin: float = 0.5         # m beyond the anchors, for an empty x or y

    def __post_init__(self) -> None:
        NON_NEGATIVE.check("room.margin", self.margin)
        for name, pair in (("room.x", self.x), ("room.y", self.y)):
            if len(pair) not in (0, 2):
                raise ConfigError(f"{name} must be [min, max] in m or left out, got {list(pair)}")
            FINITE.check_all(name, pair)
            if len(pair) == 2 and not pair[0] < pair[1]:
                raise ConfigError(f"{name} must be [min, max] with min < max, got {list(pair)}")

    def box(self, anchors: tuple[AnchorConfig, ...]) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) m of the room of a vehicle with `anchors`."""
        return self.box_around([a.position for a in anchors])

    def box_around(self, positions: Iterable[Sequence[float]]) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) m of the room around anchors at `positions` (m, ENU)."""
        points = list(positions)
        xs = [float(p[0]) for p in points]
        ys = [float(p[1]) for p in points]
        x = self.x if self.x else (min(xs) - self.margin, max(xs) + self.margin)
        y = self.y if self.y else (min(ys) - self.margin, max(ys) + self.margin)
        return (float(x[0]), float(x[1]), float(y[0]), float(y[1]))


# The estimator steps once per fix: its model step h = 1 / estimator.rate_hz must be the fix period.
RATE_TOLERANCE = 0.01


@dataclass(frozen=True)
class VehicleConfig:
    """One vehicle of a fleet (`[[vehicles]]` in TOML): its id (the key segment, "uav3"), where its
    plant starts (m, ENU) and its setpoint (x m, y m, psi rad)."""

    id: str
    start: tuple[float, float, float]
    setpoint: tuple[float, float, float]

    def __post_init__(self) -> None:
        Keys("uwbquad", self.id)  # a key segment: letters, digits, '_' or '-'
        FINITE.check_all(f"vehicle {self.id}.start", self.start)
        FINITE.check_all(f"vehicle {self.id}.setpoint", self.setpoint)


@dataclass(frozen=True)
class StackConfig:
    root: str = "uwbquad"
    vehicle: str = "uav0"
    seed: int = 0
    plant: PlantConfig = field(default_factory=PlantConfig)
    uwb: UwbConfig = field(default_factory=UwbConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    links: tuple[LinkConfig, ...] = ()
    bus: BusConfig = field(default_factory=BusConfig)
    room: RoomConfig = field(default_factory=RoomConfig)
    # A fleet under one root; empty: the one vehicle `vehicle`, starting at plant.initial_position and
    # flying to controller.reference (fleet() gives each vehicle's own StackConfig).
    vehicles: tuple[VehicleConfig, ...] = ()

    def __post_init__(self) -> None:
        COUNT.check("seed", self.seed)
        self._check_vehicles()
        # Fields each valid alone, impossible together.
        est, uwb, fix = self.estimator.rate_hz, self.uwb.rate_hz, self.uwb.fix_rate_hz
        if abs(est - uwb) > RATE_TOLERANCE * uwb and (not self.uwb.slotted or self.uwb.slot_time == 0):
            raise ConfigError(f"estimator.rate_hz ({est:g} Hz) must equal uwb.rate_hz ({uwb:g} Hz): "
                              "the estimator steps once per fix")
        # Slotted (TDoA, "slot"): a fix per cycle of the anchors, whatever uwb.rate_hz says.
        if abs(est - fix) > RATE_TOLERANCE * fix:
            raise ConfigError(f"estimator.rate_hz ({est:g} Hz) must equal the fix rate 1 / (anchors x "
                              f"uwb.slot_time) ({fix:g} Hz, {len(self.uwb.anchors)} anchors, uwb.slot_time "
                              f"{self.uwb.slot_time:g} s): the estimator steps once per fix")
        x_min, x_max, y_min, y_max = self.room_box
        rx, ry = self.controller.reference[0], self.controller.reference[1]
        if not (x_min <= rx <= x_max and y_min <= ry <= y_max):
            raise ConfigError(f"controller.reference ({rx:g}, {ry:g}) m is outside the room (room: x in "
                              f"[{x_min:g}, {x_max:g}] m, y in [{y_min:g}, {y_max:g}] m)")
        if self.bus.health_period > self.bus.max_age:
            raise ConfigError(f"bus.health_period ({self.bus.health_period:g} s) must not exceed bus.max_age "
                              f"({self.bus.max_age:g} s): health would arrive stale")
        for link in self.links:
            if link.delay + 3.0 * link.jitter >= self.bus.max_age:
                raise ConfigError(f"link {link.service}<-{link.topic}.delay + 3 x jitter "
                                  f"({link.delay + 3.0 * link.jitter:g} s) must be below bus.max_age "
                                  f"({self.bus.max_age:g} s): its messages would arrive stale")

    @property
    def room_box(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) m: where setpoints are accepted (room, from uwb.anchors)."""
        return self.room.box(self.uwb.anchors)

    def _check_vehicles(self) -> None:
        if not self.vehicles:
            return
        if len(self.vehicles) > MAX_VEHICLES:
            raise ConfigError(f"vehicles lists {len(self.vehicles)} vehicles; at most {MAX_VEHICLES} fly on one bus")
        ids = [v.id for v in self.vehicles]
        if len(set(ids)) != len(ids):
            raise ConfigError(f"vehicles has duplicate ids {sorted({i for i in ids if ids.count(i) > 1})}")
        x_min, x_max, y_min, y_max = self.room_box
        for v in self.vehicles:
            for what, (px, py) in (("setpoint", v.setpoint[:2]), ("start", v.start[:2])):
                if not (x_min <= px <= x_max and y_min <= py <= y_max):
                    raise ConfigError(f"vehicle {v.id}.{what} ({px:g}, {py:g}) m is outside the room (x in "
                                      f"[{x_min:g}, {x_max:g}] m, y in [{y_min:g}, {y_max:g}] m)")
            START_ALTITUDE.check(f"vehicle {v.id}.start z", v.start[2])
        # As the grid (grid_fleet): two vehicles starting or holding closer than this would collide (a
        # vehicle holds its setpoint's x, y at its start altitude).
        for a, b in itertools.combinations(self.vehicles, 2):
            hold_a, hold_b = (*a.setpoint[:2], a.start[2]), (*b.setpoint[:2], b.start[2])
            for what, pa, pb in (("start", a.start, b.start), ("setpoint", hold_a, hold_b)):
                gap = math.dist(pa, pb)
                if gap < MIN_VEHICLE_SPACING:
                    raise ConfigError(f"vehicles {a.id} and {b.id}: their {what}s are {gap:.2f} m apart, under "
                                      f"the {MIN_VEHICLE_SPACING:g} m vehicles keep apart")

    @property
    def fleet_size(self) -> int:
        return max(1, len(self.vehicles))

    def fleet(self) -> tuple[StackConfig, ...]:
        """Each vehicle's own configuration, in fleet order (the index that derives its random
        streams and its ranging slot): `vehicles` empty, just this one; else this configuration with
        the vehicle's id, start (plant.initial_position, the estimator's initial x, y and its
        altitude, estimator.range_altitude and uwb.known_altitude) and setpoint (controller.reference)."""
        if not self.vehicles:
            return (self,)
        out = []
        for v in self.vehicles:
            state = list(self.estimator.initial_state)
            state[X], state[Y] = v.start[0], v.start[1]
            out.append(replace(
                self, vehicle=v.id, vehicles=(),
                plant=replace(self.plant, initial_position=v.start),
                estimator=replace(self.estimator, initial_state=tuple(state), range_altitude=v.start[2]),
                uwb=replace(self.uwb, known_altitude=v.start[2]),
                controller=replace(self.controller, reference=v.setpoint)))
        return tuple(out)

    def vehicle_config(self, vehicle: str) -> StackConfig | None:
        """The configuration of fleet vehicle `vehicle` (fleet()), None when the fleet has no such id."""
        return next((vcfg for vcfg in self.fleet() if vcfg.vehicle == vehicle), None)


# Cells of a generated grid keep this far (m) inside the room's box: the anchors' edges give poor fixes.
GRID_INSET = 1.0


def grid_fleet(cfg: StackConfig, n: int) -> StackConfig:
    """cfg with `n` vehicles laid out on a grid (`uwbquad up --vehicles N`); n = 1 is cfg itself,
    today's one vehicle.

    The rule: the room's box (StackConfig.room_box) less GRID_INSET m on every side is cut into
    cols = ceil(sqrt(n)) by rows = ceil(n / cols) equal cells, filled row by row from (x_min, y_min).
    Vehicle k ("uav<k>") starts a quarter cell right of and below its cell's centre, at cfg's start
    altitude, and its setpoint is a quarter cell left of and above it (the paper's -x, +y move, half a
    cell long), at heading 0; so setpoints (and starts) are a cell apart. Refused (ConfigError): a
    config that lists vehicles already, n beyond common.constraints.VEHICLES, and cells smaller than
    MIN_VEHICLE_SPACING m."""
    VEHICLES.check("--vehicles", n)
    if cfg.vehicles:
        raise ConfigError(f"--vehicles {n}: the configuration lists its own {len(cfg.vehicles)} vehicles; "
                          "give one or the other")
    if n == 1:
        return cfg
    x_min, x_max, y_min, y_max = cfg.room_box
    x_min, x_max, y_min, y_max = x_min + GRID_INSET, x_max - GRID_INSET, y_min + GRID_INSET, y_max - GRID_INSET
    cols = math.ceil(math.sqrt(n))
    rows = math.ceil(n / cols)
    cw, ch = (x_max - x_min) / cols, (y_max - y_min) / rows
    if min(cw, ch) < MIN_VEHICLE_SPACING:
        raise ConfigError(f"--vehicles {n} does not fit the room: a {cols} x {rows} grid leaves cells of "
                          f"{cw:.2f} m x {ch:.2f} m, under the {MIN_VEHICLE_SPACING:g} m vehicles keep apart")
    z = cfg.plant.initial_position[2]
    vehicles = []
    for k in range(n):
        cx, cy = x_min + (k % cols + 0.5) * cw, y_min + (k // cols + 0.5) * ch
        vehicles.append(VehicleConfig(f"uav{k}", (cx + cw / 4, cy - ch / 4, z), (cx - cw / 4, cy + ch / 4, 0.0)))
    return replace(cfg, vehicles=tuple(vehicles))


def _convert(tp: Any, value: Any, path: str) -> Any:
    origin = typing.get_origin(tp)
    if is_dataclass(tp) and isinstance(tp, type):
        return from_dict(tp, value, path)
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{path} must be a list, got {type(value).__name__}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{path}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{path} must have {len(args)} entries, got {len(value)}")
        return tuple(_convert(a, v, f"{path}[{i}]") for i, (a, v) in enumerate(zip(args, value, strict=True)))
    if origin in (typing.Union, types.UnionType):
        raise ConfigError(f"{path}: union types are not supported in configuration")
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path} must be true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{path} must be an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{path} must be a number, got {value!r}")
        return float(value)
    if isinstance(tp, type) and issubclass(tp, StrEnum):
        if not isinstance(value, str) or value not in set(tp):
            raise ConfigError(f"{path} must be one of {choices(tp)}, got {value!r}")
        return tp(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path} must be a string, got {value!r}")
        return value
    raise ConfigError(f"{path}: unsupported configuration type {tp!r}")


def from_dict(cls: type[T], data: Any, path: str = "") -> T:
    """Build dataclass `cls` from a mapping; missing keys take defaults, unknown keys are refused."""
    where = path or cls.__name__
    if not isinstance(data, dict):
        raise ConfigError(f"{where} must be a table/object, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    known = {f.name: f for f in fields(cls)}  # type: ignore[arg-type]
    unknown = set(data) - set(known)
    if unknown:
        raise ConfigError(f"{where}: unknown keys {sorted(unknown)}; known keys are {sorted(known)}")
    kwargs = {}
    for name, f in known.items():
        if name in data:
            kwargs[name] = _convert(hints[name], data[name], f"{path}.{name}" if path else name)
        elif f.default is MISSING and f.default_factory is MISSING:
            raise ConfigError(f"{where}.{name} is required")
    try:
        return cls(**kwargs)
    except TypeError as exc:
        raise ConfigError(f"{where}: {exc}") from None


def load_config(path: str | Path) -> StackConfig:
    """Read a StackConfig from a .json or .toml file."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"configuration file {str(p)!r} does not exist")
    text = p.read_text()
    try:
        data = tomllib.loads(text) if p.suffix == ".toml" else json.loads(text)
    except (json.JSONDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"configuration file {str(p)!r} is not valid {p.suffix[1:] or 'JSON'}: {exc}") from None
    return from_dict(StackConfig, data)


def with_overrides(cfg: T, **changes: Any) -> T:
    """A copy of a frozen config with fields replaced (validated again)."""
    return replace(cfg, **changes)  # type: ignore[type-var]
