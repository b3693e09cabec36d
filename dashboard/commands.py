"""Commands the dashboard sends, built from what a person typed and refused when impossible.

Each builder returns the message to publish (stamp 0; the bus thread stamps it when it publishes) or
raises ConfigError naming the field and value, which the page shows. The services validate again on
receipt; refusing here keeps an impossible value from ever leaving the page.
"""

from __future__ import annotations

import math

from uwbquad.common.errors import ConfigError
from uwbquad.common.keys import Topic
from uwbquad.common.messages import AnchorCommand, EstimatorCommand, LinkCommand, Setpoint
from uwbquad.common.vocabulary import EstimatorKind, choices
from uwbquad.dashboard.scene import RoomBounds

# The link the page controls: the estimator's subscription to the UWB fix.
LINK_SERVICE = "estimator"
LINK_TOPIC = Topic.FIX.value


def _finite(name: str, value: float) -> float:
    v = float(value)
    if not math.isfinite(v):
        raise ConfigError(f"{name} must be a finite number, got {value!r}")
    return v


def _nonneg(name: str, value: float, unit: str) -> float:
    v = _finite(name, value)
    if v < 0:
        raise ConfigError(f"{name} must be >= 0 {unit}, got {v:g} {unit}")
    return v


def _probability(name: str, value: float) -> float:
    v = _finite(name, value)
    if not 0.0 <= v <= 1.0:
        raise ConfigError(f"{name} must be a probability in [0, 1], got {v:g}")
    return v


def setpoint_command(x: float, y: float, psi: float, bounds: RoomBounds) -> Setpoint:
    """Reference [x m, y m, psi rad] (ENU), refused outside the room bounds or for |psi| > pi."""
    x = _finite("setpoint x", x)
    y = _finite("setpoint y", y)
    psi = _finite("setpoint psi", psi)
    if not bounds.x_min <= x <= bounds.x_max:
        raise ConfigError(f"setpoint x = {x:g} m is outside the room (x in [{bounds.x_min:g}, {bounds.x_max:g}] m)")
    if not bounds.y_min <= y <= bounds.y_max:
        raise ConfigError(f"setpoint y = {y:g} m is outside the room (y in [{bounds.y_min:g}, {bounds.y_max:g}] m)")
    if abs(psi) > math.pi:
        raise ConfigError(f"setpoint psi = {psi:g} rad is outside [-pi, pi]")
    return Setpoint(stamp=0.0, reference=[x, y, psi])


def link_command(delay: float, jitter: float, loss: float) -> LinkCommand:
    """The estimator's link to the UWB fix: delay s, jitter s (std), loss probability."""
    return LinkCommand(stamp=0.0, service=LINK_SERVICE, topic=LINK_TOPIC,
                       delay=_nonneg("link delay", delay, "s"), jitter=_nonneg("link jitter", jitter, "s"),
                       loss=_probability("link loss", loss))


def estimator_command(kind: str, sigma: float, *, reset: bool = False) -> EstimatorCommand:
    """Switch to `kind` with kernel size sigma (> 0), optionally resetting the filter."""
    if kind not in set(EstimatorKind):
        raise ConfigError(f"estimator kind must be one of {choices(EstimatorKind)}, got {kind!r}")
    s = _finite("estimator sigma", sigma)
    if s <= 0:
        raise ConfigError(f"estimator sigma must be > 0, got {s:g}")
    return EstimatorCommand(stamp=0.0, kind=kind, sigma=s, reset=reset)


def anchor_command(anchor_id: int, *, occluded: bool, nlos_bias: float, nlos_spread: float,
                   nlos_dropout: float, heavy_tail: bool) -> AnchorCommand:
    """One anchor's NLOS state: bias m (>= 0), spread m (>= 0), extra dropout probability."""
    return AnchorCommand(stamp=0.0, anchor_id=int(anchor_id), occluded=bool(occluded),
                         nlos_bias=_nonneg("NLOS bias", nlos_bias, "m"),
                         nlos_spread=_nonneg("NLOS spread", nlos_spread, "m"),
                         nlos_dropout=_probability("NLOS dropout", nlos_dropout), heavy_tail=bool(heavy_tail))
