"""Each shared rule (common.constraints) refuses the same values in configuration and on the wire, in
the same words, and the dashboard's commands refuse them through the message's own validation."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import pytest

from uwbquad.common.config import EstimatorConfig, LinkConfig, PlantConfig, StackConfig, UwbConfig
from uwbquad.common.constraints import (
    COUNT,
    FINITE,
    LINK_DELAY,
    LINK_JITTER,
    LINK_LOSS,
    NLOS_BIAS,
    NLOS_DROPOUT,
    NLOS_SPREAD,
    OPEN_PROBABILITY,
    POSITIVE,
    PROBABILITY,
    SIGMA,
    Constraint,
)
from uwbquad.common.errors import ConfigError, MessageError
from uwbquad.common.messages import (
    AnchorCommand,
    EstimatorCommand,
    LinkCommand,
    Message,
    Setpoint,
    UwbFix,
    decode,
    encode,
)

# Values around every bound the rules use, and the non-finite ones.
PROBES = [-math.inf, -1.0, -1e-12, 0.0, 1e-12, 0.5, 1.0, 1.0 + 1e-12, 3.0, 1e300, math.inf, math.nan]


def _link(**kw: float) -> Message:
    settings = {"delay": 0.0, "jitter": 0.0, "loss": 0.0, **kw}
    return LinkCommand(stamp=0.0, service="estimator", topic="uwb/fix", **settings)


# (constraint, config built with value v, its field path, message built with v, the message field)
SHARED: list[tuple[Constraint, Callable[[float], Any], str, Callable[[float], Message], str]] = [
    (LINK_DELAY, lambda v: LinkConfig("estimator", "uwb/fix", delay=v), r"link estimator<-uwb/fix\.delay",
     lambda v: _link(delay=v), "delay"),
    (LINK_JITTER, lambda v: LinkConfig("estimator", "uwb/fix", jitter=v), r"link estimator<-uwb/fix\.jitter",
     lambda v: _link(jitter=v), "jitter"),
    (LINK_LOSS, lambda v: LinkConfig("estimator", "uwb/fix", loss=v), r"link estimator<-uwb/fix\.loss",
     lambda v: _link(loss=v), "loss"),
    (NLOS_BIAS, lambda v: UwbConfig(nlos_bias=v), r"uwb\.nlos_bias",
     lambda v: AnchorCommand(stamp=0.0, anchor_id=0, nlos_bias=v), "nlos_bias"),
    (NLOS_SPREAD, lambda v: UwbConfig(nlos_spread=v), r"uwb\.nlos_spread",
     lambda v: AnchorCommand(stamp=0.0, anchor_id=0, nlos_spread=v), "nlos_spread"),
    (NLOS_DROPOUT, lambda v: UwbConfig(nlos_dropout=v), r"uwb\.nlos_dropout",
     lambda v: AnchorCommand(stamp=0.0, anchor_id=0, nlos_dropout=v), "nlos_dropout"),
    (SIGMA, lambda v: EstimatorConfig(sigma=v), r"estimator\.sigma",
     lambda v: EstimatorCommand(stamp=0.0, kind="mcc_kf", sigma=v, reset=False), "sigma"),  # type: ignore[arg-type]
    (FINITE, lambda v: PlantConfig(initial_yaw=v), r"plant\.initial_yaw",
     lambda v: Setpoint(stamp=0.0, reference=[2.0, 4.0, v]), "reference[2]"),
]
IDS = [c.name for c, *_ in SHARED]


def _config_accepts(build: Callable[[float], Any], v: float) -> bool:
    try:
        build(v)
    except ConfigError:
        return False
    return True


def _wire_accepts(build: Callable[[float], Message], v: float) -> bool:
    msg = build(v)
    try:
        decode(encode(msg), type(msg))
    except MessageError:
        return False
    return True


@pytest.mark.parametrize(("rule", "config", "path", "message", "field"), SHARED, ids=IDS)
def test_configuration_and_wire_accept_exactly_the_values_the_rule_holds(
        rule: Constraint, config: Callable[[float], Any], path: str, message: Callable[[float], Message],
        field: str) -> None:
    held = [rule.holds(v) for v in PROBES]
    assert any(held) and not all(held)
    assert [_config_accepts(config, v) for v in PROBES] == held
    assert [_wire_accepts(message, v) for v in PROBES] == held


@pytest.mark.parametrize(("rule", "config", "path", "message", "field"), SHARED, ids=IDS)
def test_a_refused_value_is_named_in_the_rules_words_in_both(
        rule: Constraint, config: Callable[[float], Any], path: str, message: Callable[[float], Message],
        field: str) -> None:
    for v in (v for v in PROBES if not rule.holds(v)):
        with pytest.raises(ConfigError, match=rf"^{path} ") as cfg_error:
            config(v)
        msg = message(v)
        with pytest.raises(MessageError) as wire_error:
            decode(encode(msg), type(msg))
        assert wire_error.value.reason == ("bad_value" if math.isfinite(v) else "non_finite")
        assert wire_error.value.field == field
        assert wire_error.value.problem == rule.problem(v)
        assert str(cfg_error.value).endswith(rule.problem(v))


@pytest.mark.parametrize(("rule", "good", "bad"), [
    (FINITE, [-1e300, 0.0, 1e300], [math.nan, math.inf, -math.inf]),
    (POSITIVE, [1e-300, 1.0], [0.0, -1.0, math.inf, math.nan]),
    (PROBABILITY, [0.0, 0.5, 1.0], [-1e-9, 1.0 + 1e-9, math.nan]),
    (OPEN_PROBABILITY, [1e-9, 0.997], [0.0, 1.0, math.nan]),
    (LINK_DELAY, [0.0, 0.2], [-1e-9, math.inf]),
    (NLOS_DROPOUT, [0.0, 1.0], [-0.1, 1.2]),
    (SIGMA, [1e-6, 3.0], [0.0, -3.0]),
])
def test_each_rule_holds_for_its_good_values_only(rule: Constraint, good: list[float], bad: list[float]) -> None:
    assert all(rule.holds(v) for v in good)
    assert not any(rule.holds(v) for v in bad)
    for v in bad:
        with pytest.raises(ConfigError, match=r"^the field must be"):
            rule.check("the field", v)


def test_the_words_carry_the_rule_and_the_unit() -> None:
    assert LINK_DELAY.problem(-0.01) == "must be in [0, 5] s, got -0.01 s"
    assert NLOS_BIAS.problem(-0.1) == "must be in [0, 100] m, got -0.1 m"
    assert LINK_LOSS.problem(1.5) == "must be a probability in [0, 1], got 1.5"
    assert OPEN_PROBABILITY.problem(1.0) == "must be a probability in (0, 1), got 1"
    assert SIGMA.problem(0.0) == "must be in [1e-06, 1e+12], got 0"
    assert LINK_JITTER.problem(math.nan) == "must be a finite number, got nan"
    assert FINITE.problem("x") == "must be a number, got 'x'"
    with pytest.raises(ConfigError, match="must be a number"):
        POSITIVE.check("flag", True)  # a bool is no number here, as on the wire


def test_a_count_is_a_non_negative_integer_in_configuration_and_on_the_wire() -> None:
    for bad in (-1, 1.0, True):
        assert not COUNT.holds(bad)
        with pytest.raises(ConfigError, match=r"^seed must be"):
            StackConfig(seed=bad)  # type: ignore[arg-type]
    fix = UwbFix(stamp=0.0, seq=-1, position=[0.0, 0.0, 0.0], n_used=0, residual_rms=0.0, filtered=False)
    with pytest.raises(MessageError) as err:
        decode(encode(fix), UwbFix)
    assert (err.value.reason, err.value.field, err.value.problem) == ("bad_value", "seq", COUNT.problem(-1))
    assert COUNT.problem(-1) == "must be >= 0, got -1"
    StackConfig(seed=0)
