"""The rules on numbers that configuration and messages share, each written once.

A `Constraint` is a finite number within optional bounds, with the unit it is in and the words of its
error. Configuration calls `check` (ConfigError naming the field); a message field carries `meta` in
its annotation, so msgspec applies the same bounds while decoding, and the decoder's refusal quotes
the same words (`common.messages`). The dashboard's commands are refused by the message's own
validation, so a rule here is the only copy of it.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from numbers import Integral, Real
from typing import Any

import msgspec

from uwbquad.common.errors import ConfigError

FLOAT_MAX = 1.7976931348623157e308  # the largest finite double: bounds at +-FLOAT_MAX refuse NaN and inf

# An MCC weight (eq. 13) below this means the measurement was, in effect, ignored: the estimator's
# position failsafe counts such an estimate as backed by no usable measurement, and so does the
# controller's integrator rollback at a loss.
LOCKED_WEIGHT = 1e-3

# The key under which a message field's msgspec.Meta carries its Constraint (read by the decoder's
# refusal to word its error).
META_KEY = "constraint"


@dataclass(frozen=True, eq=False)
class Constraint:
    """A finite number with optional bounds (gt/ge below, lt/le above) in `unit` (SI; "" for none);
    with `integer`, an integer (a count, an index).

    `noun` names what kind of number it is in errors ("a probability"); `name` names the rule itself.
    """

    name: str
    unit: str = ""
    gt: float | None = None
    ge: float | None = None
    lt: float | None = None
    le: float | None = None
    noun: str = ""
    integer: bool = False

    def holds(self, value: float) -> bool:
        """Whether `value` is finite (an integer, for an integer rule) and within the bounds."""
        if self.integer and (isinstance(value, bool) or not isinstance(value, Integral)):
            return False
        return (math.isfinite(value)
                and (self.gt is None or value > self.gt) and (self.ge is None or value >= self.ge)
                and (self.lt is None or value < self.lt) and (self.le is None or value <= self.le))

    @property
    def rule(self) -> str:
        """The bounds as a person reads them: ">= 0 s", "> 0", "a probability in [0, 1]", "a finite number"."""
        low = (f"{self.gt:g}", "(") if self.gt is not None else (f"{self.ge:g}", "[") if self.ge is not None else None
        high = (f"{self.lt:g}", ")") if self.lt is not None else (f"{self.le:g}", "]") if self.le is not None else None
        unit = f" {self.unit}" if self.unit else ""
        if low is not None and high is not None:
            text = f"in {low[1]}{low[0]}, {high[0]}{high[1]}{unit}"
        elif low is not None:
            text = f"{'>' if low[1] == '(' else '>='} {low[0]}{unit}"
        elif high is not None:
            text = f"{'<' if high[1] == ')' else '<='} {high[0]}{unit}"
        else:
            return self.noun or "a finite number"
        return f"{self.noun} {text}" if self.noun else text

    def problem(self, value: object) -> str:
        """What is wrong with `value`, to follow the field's name: "must be >= 0 s, got -0.1 s"."""
        if isinstance(value, bool) or not isinstance(value, Real):
            return f"must be {'an integer' if self.integer else 'a number'}, got {value!r}"
        if self.integer and not isinstance(value, Integral):
            return f"must be an integer, got {value!r}"
        if not math.isfinite(value):
            return f"must be a finite number, got {value!r}"
        unit = f" {self.unit}" if self.unit else ""
        return f"must be {self.rule}, got {value:g}{unit}"

    def check(self, what: str, value: float) -> float:
        """`value` if it holds, else ConfigError "<what> must be ..., got ..."."""
        if isinstance(value, bool) or not isinstance(value, Real) or not self.holds(value):
            raise ConfigError(f"{what} {self.problem(value)}")
        return value

    def check_all(self, what: str, values: Iterable[float]) -> None:
        """check() each of `values`, naming the bad one as what[i]."""
        for i, v in enumerate(values):
            self.check(f"{what}[{i}]", v)

    @property
    def meta(self) -> msgspec.Meta:
        """The same bounds for a msgspec annotation (a float's open sides get +-FLOAT_MAX: finite)."""
        bounds: dict[str, Any] = {"description": self.name, "extra": {META_KEY: self}}
        if self.integer:
            bounds.update({k: getattr(self, k) for k in ("gt", "ge", "lt", "le") if getattr(self, k) is not None})
            return msgspec.Meta(**bounds)
        bounds.update({"gt": self.gt} if self.gt is not None else {"ge": -FLOAT_MAX if self.ge is None else self.ge})
        bounds.update({"lt": self.lt} if self.lt is not None else {"le": FLOAT_MAX if self.le is None else self.le})
        return msgspec.Meta(**bounds)


# General rules.
FINITE = Constraint("finite")
POSITIVE = Constraint("positive", gt=0.0)
NON_NEGATIVE = Constraint("non-negative", ge=0.0)
PROBABILITY = Constraint("probability", ge=0.0, le=1.0, noun="a probability")
OPEN_PROBABILITY = Constraint("probability strictly between 0 and 1", gt=0.0, lt=1.0, noun="a probability")

COUNT = Constraint("count", ge=0, integer=True)
FALSE_ALARM = Constraint("false-alarm probability", ge=0.0, lt=1.0, noun="a probability")
KERNEL_EFFICIENCY = Constraint("Gaussian efficiency of a robust kernel", gt=0.0, le=1.0)
BOOT = Constraint("boot id of a publishing instance", ge=0, lt=2**31, integer=True)

# Sizes: the most anchors one layout (or one round of ranges) may list; a real installation has a
# handful, and the dashboard draws each one.
MAX_ANCHORS = 64
# A fleet on one bus: at most MAX_VEHICLES vehicles. Two-way ranging shares each UWB period between the
# tags (services/uwb/service.py): at the default 20 Hz, 100 tags leave each one a 0.5 ms slot.
MAX_VEHICLES = 100
VEHICLES = Constraint("number of vehicles in one fleet", ge=1, le=MAX_VEHICLES, integer=True)
# Processes one deterministic fleet flight may be cut over (flight.sim.simulate_fleet): one per vehicle at most.
SIM_WORKERS = Constraint("worker processes of a deterministic fleet flight", ge=1, le=MAX_VEHICLES, integer=True)
# m: the closest two setpoints (or starts) of a generated grid may be (`uwbquad up --vehicles N`).
MIN_VEHICLE_SPACING = 0.5
# m: a vehicle's start altitude (`[[vehicles]]` start z): on the floor (z = 0) or above it, and under
# an indoor UWB room's ceiling; the anchors' heights (a few m) bound where a fix is any good.
START_ALTITUDE = Constraint("start altitude", unit="m", ge=0.0, le=20.0)
# s between two UWB slots (the "slot" schedule, TDoA): a UWB packet takes ~0.1-1 ms on air, and at
# shorter slots a timer fires so often that a flight of seconds never ends (1e-9 s hung `uwbquad sim`).
SLOT_PERIOD = Constraint("UWB slot period", unit="s", ge=1e-4)

# Physical quantities with their unit.
RANGE = Constraint("two-way range", unit="m", ge=0.0)
# sigma 1e9 is the KF limit the bench uses; 1e-300 made every weight exactly 0 (eq. 13).
SIGMA = Constraint("MCC kernel size sigma", ge=1e-6, le=1e12)
# Emulated links stay well inside the default bus.max_age (10 s), so a delayed message still counts.
LINK_DELAY = Constraint("link delay", unit="s", ge=0.0, le=5.0)
LINK_JITTER = Constraint("link jitter (std of the delay)", unit="s", ge=0.0, le=1.0)
LINK_LOSS = Constraint("link loss probability", ge=0.0, le=1.0, noun="a probability")
NLOS_BIAS = Constraint("NLOS bias (excess path when occluded)", unit="m", ge=0.0, le=100.0)
NLOS_SPREAD = Constraint("NLOS spread (extra std when occluded)", unit="m", ge=0.0, le=100.0)
# A quartz of a UWB radio is rated at 10 to 20 ppm; 1000 ppm is far beyond any working clock.
CLOCK_SKEW = Constraint("clock rate error", unit="ppm", ge=-1000.0, le=1000.0)
NLOS_DROPOUT = Constraint("NLOS dropout (extra probability of a missing range)", ge=0.0, le=1.0,
                          noun="a probability")

# Tunables of configuration (SI): outside these the services are dead or hang, not merely untuned.
RATE = Constraint("rate", unit="Hz", gt=0.0, le=1000.0)
VARIANCE = Constraint("variance (a diagonal covariance entry)", ge=1e-12, le=1e6)
PROCESS_VARIANCE = Constraint("process noise variance", ge=0.0, le=1e6)
# The propagation matrices grow as substeps squared (20000: 89 GiB); 200 is 20x the default 1 kHz.
SUBSTEPS = Constraint("integration substeps per publication", ge=1, le=200, integer=True)
HEALTH_PERIOD = Constraint("health period", unit="s", ge=0.01, le=60.0)
# s a fleet process holds what it publishes to bundle it (common/bus/bundle.py): each hop's added delay.
BUNDLE_WINDOW = Constraint("bundle window", unit="s", ge=0.0, le=0.05)
NOISE_STD = Constraint("noise standard deviation", ge=0.0, le=100.0)
TIMEOUT = Constraint("timeout", unit="s", gt=0.0, le=60.0)
WINDOW = Constraint("window length (samples)", ge=0, le=99, integer=True)
LQR_WEIGHT = Constraint("LQR weight", ge=0.0, le=1e9)
LQR_INPUT_WEIGHT = Constraint("LQR input weight", ge=1e-9, le=1e9)
# The controller's saturation may not exceed the autopilot's own limits (DJI Matrice 100, see
# services/plant/core.py): 35 deg of tilt, 150 deg/s of yaw rate.
TILT_LIMIT = Constraint("tilt set-point limit", unit="rad", gt=0.0, le=math.radians(35.0))
YAW_RATE_LIMIT = Constraint("yaw-rate set-point limit", unit="rad/s", gt=0.0, le=math.radians(150.0))
