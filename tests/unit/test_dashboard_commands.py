"""The dashboard refuses impossible commands before they leave the page, naming the field."""

from __future__ import annotations

import math
from collections.abc import Callable

import pytest

from uwbquad.common.errors import ConfigError
from uwbquad.common.keys import Topic
from uwbquad.common.messages import AnchorCommand, EstimatorCommand, LinkCommand, Setpoint, decode, encode
from uwbquad.dashboard import commands
from uwbquad.dashboard.scene import RoomBounds

BOUNDS = RoomBounds(-0.5, 6.5, -1.0, 7.0)


def test_a_setpoint_inside_the_room_is_sent_as_given() -> None:
    sp = commands.setpoint_command(2.0, 4.0, 0.5, BOUNDS)
    assert isinstance(sp, Setpoint) and sp.reference == [2.0, 4.0, 0.5]
    assert decode(encode(sp), Setpoint).reference == [2.0, 4.0, 0.5]


@pytest.mark.parametrize(("x", "y", "psi", "field"), [
    (6.6, 3.0, 0.0, "setpoint x"), (-0.6, 3.0, 0.0, "setpoint x"), (3.0, 7.2, 0.0, "setpoint y"),
    (3.0, -1.1, 0.0, "setpoint y"), (3.0, 3.0, 3.2, "setpoint psi"), (math.nan, 3.0, 0.0, "setpoint x"),
    (3.0, math.inf, 0.0, "setpoint y"), (3.0, 3.0, math.nan, "setpoint psi"),
])
def test_setpoints_outside_the_room_or_not_finite_are_refused(x: float, y: float, psi: float, field: str) -> None:
    with pytest.raises(ConfigError, match=field):
        commands.setpoint_command(x, y, psi, BOUNDS)


def test_the_link_command_names_the_estimators_fix_link() -> None:
    cmd = commands.link_command(0.05, 0.01, 0.1)
    assert isinstance(cmd, LinkCommand)
    assert (cmd.service, cmd.topic, cmd.delay, cmd.jitter, cmd.loss) == ("estimator", Topic.FIX.value, 0.05, 0.01, 0.1)
    decode(encode(cmd), LinkCommand)  # the services' own validation accepts it


@pytest.mark.parametrize(("delay", "jitter", "loss", "field"), [
    (-0.01, 0.0, 0.0, "link delay"), (0.0, -1.0, 0.0, "link jitter"), (0.0, 0.0, 1.5, "link loss"),
    (math.nan, 0.0, 0.0, "link delay"), (0.0, math.inf, 0.0, "link jitter"),
])
def test_impossible_link_settings_are_refused(delay: float, jitter: float, loss: float, field: str) -> None:
    with pytest.raises(ConfigError, match=field):
        commands.link_command(delay, jitter, loss)


def test_estimator_switch_carries_kind_sigma_and_reset() -> None:
    cmd = commands.estimator_command("gated_kf", 2.5, reset=True)
    assert isinstance(cmd, EstimatorCommand) and (cmd.kind, cmd.sigma, cmd.reset) == ("gated_kf", 2.5, True)


@pytest.mark.parametrize(("kind", "sigma", "field"), [
    ("mcc_kf", 0.0, "sigma"), ("mcc_kf", -1.0, "sigma"), ("mcc_kf", math.nan, "sigma"), ("ukf", 1.0, "kind"),
])
def test_impossible_estimator_commands_are_refused(kind: str, sigma: float, field: str) -> None:
    with pytest.raises(ConfigError, match=field):
        commands.estimator_command(kind, sigma)


def test_anchor_command_round_trips_through_the_wire_validation() -> None:
    cmd = commands.anchor_command(2, occluded=True, nlos_bias=0.6, nlos_spread=0.3, nlos_dropout=0.3, heavy_tail=True)
    back = decode(encode(cmd), AnchorCommand)
    assert (back.anchor_id, back.occluded, back.nlos_bias, back.heavy_tail) == (2, True, 0.6, True)


@pytest.mark.parametrize(("bias", "spread", "dropout", "field"), [
    (-0.1, 0.3, 0.3, "NLOS bias"), (0.5, -0.3, 0.3, "NLOS spread"), (0.5, 0.3, 1.2, "NLOS dropout"),
    (math.nan, 0.3, 0.3, "NLOS bias"),
])
def test_impossible_nlos_settings_are_refused(bias: float, spread: float, dropout: float, field: str) -> None:
    with pytest.raises(ConfigError, match=field):
        commands.anchor_command(0, occluded=True, nlos_bias=bias, nlos_spread=spread, nlos_dropout=dropout,
                                heavy_tail=False)


def test_an_occlusion_toggle_is_a_partial_command_that_keeps_the_nlos_settings() -> None:
    back = decode(encode(commands.anchor_command(3, occluded=True)), AnchorCommand)
    assert (back.anchor_id, back.occluded) == (3, True)
    assert (back.nlos_bias, back.nlos_spread, back.nlos_dropout, back.heavy_tail) == (None, None, None, None)


def test_nlos_settings_alone_keep_the_occlusion() -> None:
    cmd = commands.anchor_command(1, nlos_bias=0.8, nlos_spread=0.2, nlos_dropout=0.1, heavy_tail=True)
    assert cmd.occluded is None and (cmd.nlos_bias, cmd.heavy_tail) == (0.8, True)


@pytest.mark.parametrize(("build", "words"), [
    (lambda: commands.link_command(-0.01, 0.0, 0.0), "link delay must be in [0, 5] s, got -0.01 s"),
    (lambda: commands.link_command(0.0, math.nan, 0.0), "link jitter must be a finite number, got nan"),
    (lambda: commands.estimator_command("mcc_kf", 0.0), "estimator sigma must be in [1e-06, 1e+12], got 0"),
    (lambda: commands.estimator_command("ukf", 1.0),
     "estimator kind must be one of 'kf', 'mcc_kf', 'gated_kf' or 'range_mcc', got 'ukf'"),
    (lambda: commands.anchor_command(0, nlos_dropout=1.2), "NLOS dropout must be a probability in [0, 1], got 1.2"),
    (lambda: commands.anchor_command(0, occluded="yes"), "occlusion must be true or false, got 'yes'"),  # type: ignore[arg-type]
    (lambda: commands.setpoint_command(3.0, 3.0, math.inf, BOUNDS), "setpoint psi must be a finite number, got inf"),
])
def test_a_refusal_reads_in_the_pages_words_and_the_shared_rules(build: Callable[[], object], words: str) -> None:
    with pytest.raises(ConfigError) as err:
        build()
    assert str(err.value) == words
