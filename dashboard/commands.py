"""Commands the dashboard sends, built from what a person typed and refused when impossible.

Each builder returns the message to publish (stamp 0; the bus thread stamps it when it publishes) or
raises ConfigError naming the field and value, which the page shows. The message's own validation
(`common.messages.validate`, the decoder every service runs on receipt, with the rules of
`common.constraints`) refuses it; here its error is only worded with the page's names. The one rule of
the page's own is the room: a setpoint outside the anchors' bounds.
"""

from __future__ import annotations

import math

from uwbquad.common.errors import ConfigError, MessageError
from uwbquad.common.keys import Topic
from uwbquad.common.messages import AnchorCommand, EstimatorCommand, LinkCommand, M, Setpoint, validate
from uwbquad.dashboard.scene import RoomBounds

# The link the page controls: the estimator's subscription to the UWB fix.
LINK_SERVICE = "estimator"
LINK_TOPIC = Topic.FIX.value

# Message field -> what the page calls it.
_SETPOINT = {"reference[0]": "setpoint x", "reference[1]": "setpoint y", "reference[2]": "setpoint psi"}
_LINK = {"delay": "link delay", "jitter": "link jitter", "loss": "link loss"}
_ESTIMATOR = {"kind": "estimator kind", "sigma": "estimator sigma", "reset": "estimator reset"}
_ANCHOR = {"anchor_id": "anchor id", "occluded": "occlusion", "nlos_bias": "NLOS bias", "nlos_spread": "NLOS spread",
           "nlos_dropout": "NLOS dropout", "heavy_tail": "heavy-tailed NLOS"}


def _checked(msg: M, names: dict[str, str]) -> M:
    """`msg` as the services will decode it, or ConfigError in the page's words."""
    try:
        return validate(msg)
    except MessageError as exc:
        if exc.field is None or exc.problem is None:
            raise ConfigError(f"{msg.TYPE}: {exc.detail}") from None
        raise ConfigError(f"{names.get(exc.field, exc.field)} {exc.problem}") from None


def setpoint_command(x: float, y: float, psi: float, bounds: RoomBounds) -> Setpoint:
    """Reference [x m, y m, psi rad] (ENU), refused outside the room bounds or for |psi| > pi."""
    sp = _checked(Setpoint(stamp=0.0, reference=[x, y, psi]), _SETPOINT)
    x, y, psi = sp.reference
    if not bounds.x_min <= x <= bounds.x_max:
        raise ConfigError(f"setpoint x = {x:g} m is outside the room (x in [{bounds.x_min:g}, {bounds.x_max:g}] m)")
    if not bounds.y_min <= y <= bounds.y_max:
        raise ConfigError(f"setpoint y = {y:g} m is outside the room (y in [{bounds.y_min:g}, {bounds.y_max:g}] m)")
    if abs(psi) > math.pi:
        raise ConfigError(f"setpoint psi = {psi:g} rad is outside [-pi, pi]")
    return sp


def link_command(delay: float, jitter: float, loss: float) -> LinkCommand:
    """The estimator's link to the UWB fix: delay s, jitter s (std), loss probability."""
    return _checked(LinkCommand(stamp=0.0, service=LINK_SERVICE, topic=LINK_TOPIC, delay=delay, jitter=jitter,
                                loss=loss), _LINK)


def estimator_command(kind: str, sigma: float, *, reset: bool = False) -> EstimatorCommand:
    """Switch to `kind` with kernel size sigma (> 0), optionally resetting the filter."""
    # The decoder refuses a kind that is no EstimatorKind, in the words of common.vocabulary.
    return _checked(EstimatorCommand(stamp=0.0, kind=kind, sigma=sigma, reset=reset),  # type: ignore[arg-type]
                    _ESTIMATOR)


def anchor_command(anchor_id: int, *, occluded: bool | None = None, nlos_bias: float | None = None,
                   nlos_spread: float | None = None, nlos_dropout: float | None = None,
                   heavy_tail: bool | None = None) -> AnchorCommand:
    """Change what is given of one anchor's NLOS state (None keeps a setting): occluded; bias m (>= 0);
    spread m (>= 0); extra dropout probability; heavy-tailed excess."""
    return _checked(AnchorCommand(stamp=0.0, anchor_id=anchor_id, occluded=occluded, nlos_bias=nlos_bias,
                                  nlos_spread=nlos_spread, nlos_dropout=nlos_dropout, heavy_tail=heavy_tail), _ANCHOR)
