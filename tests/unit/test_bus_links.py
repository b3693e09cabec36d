"""Link emulation: delay/jitter/loss draws against closed-form distributions (scipy.stats)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from uwbquad.common.bus.links import Link, LinkSettings, LinkTable, link_rng
from uwbquad.common.config import LinkConfig
from uwbquad.common.errors import ConfigError
from uwbquad.common.messages import LinkCommand

N = 20_000


def draws(settings: LinkSettings, n: int = N, seed: int = 3) -> list[float | None]:
    link = Link("estimator", "uwb/fix", settings, link_rng(seed, "estimator", "uwb/fix"))
    return [link.draw() for _ in range(n)]


def test_ideal_link_delivers_at_once_and_draws_nothing() -> None:
    rng = link_rng(0, "uwb", "truth")
    before = rng.bit_generator.state
    link = Link("uwb", "truth", LinkSettings(), rng)
    assert all(link.draw() == 0.0 for _ in range(100))
    assert rng.bit_generator.state == before


def test_constant_delay_is_exact() -> None:
    assert set(draws(LinkSettings(delay=0.2), n=1000)) == {0.2}


def test_loss_fraction_is_binomial() -> None:
    lost = sum(d is None for d in draws(LinkSettings(loss=0.3)))
    assert stats.binomtest(lost, N, 0.3).pvalue > 1e-3


def test_jitter_is_gaussian_around_the_delay() -> None:
    # delay >> jitter: truncation at 0 has probability ~ Phi(-10), the draws are N(delay, jitter^2).
    values = np.array(draws(LinkSettings(delay=0.1, jitter=0.01)), dtype=float)
    assert stats.kstest(values, stats.norm(loc=0.1, scale=0.01).cdf).pvalue > 1e-3


def test_jitter_without_delay_is_truncated_at_zero() -> None:
    values = np.array(draws(LinkSettings(delay=0.0, jitter=0.05)), dtype=float)
    assert values.min() == 0.0
    zeros = int(np.sum(values == 0.0))
    assert stats.binomtest(zeros, N, 0.5).pvalue > 1e-3            # P(N(0, s) <= 0) = 1/2
    positive = values[values > 0.0]
    assert stats.kstest(positive, stats.halfnorm(scale=0.05).cdf).pvalue > 1e-3


def test_every_non_ideal_draw_consumes_one_uniform_and_one_normal() -> None:
    # Whatever the settings, message i uses the (2i)-th and (2i+1)-th numbers of the link's stream,
    # so paired runs stay aligned when a link's loss changes.
    reference = link_rng(5, "controller", "estimate")
    u = np.empty(50)
    z = np.empty(50)
    for i in range(50):
        u[i] = reference.random()
        z[i] = reference.standard_normal()
    for settings in (LinkSettings(loss=0.5), LinkSettings(delay=0.02, jitter=0.01, loss=0.2)):
        link = Link("controller", "estimate", settings, link_rng(5, "controller", "estimate"))
        got = [link.draw() for _ in range(50)]
        want = [None if u[i] < settings.loss else max(0.0, settings.delay + settings.jitter * z[i])
                for i in range(50)]
        assert got == want


def test_link_generators_depend_only_on_seed_service_and_topic() -> None:
    a = link_rng(7, "estimator", "uwb/fix").random(5)
    b = link_rng(7, "estimator", "uwb/fix").random(5)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, link_rng(7, "estimator", "imu").random(5))
    assert not np.array_equal(a, link_rng(7, "controller", "uwb/fix").random(5))
    assert not np.array_equal(a, link_rng(8, "estimator", "uwb/fix").random(5))


def test_table_keeps_only_its_own_service_links() -> None:
    table = LinkTable("estimator", 0, [
        LinkConfig("estimator", "uwb/fix", delay=0.05, jitter=0.01, loss=0.1),
        LinkConfig("controller", "estimate", delay=0.3),
    ])
    assert table.settings() == {"uwb/fix": LinkSettings(0.05, 0.01, 0.1)}
    assert table.get("estimate") is None


def test_link_command_changes_the_link_subscriptions_hold() -> None:
    table = LinkTable("estimator", 0)
    link = table.link("uwb/fix")
    assert link.ideal
    assert not table.apply(LinkCommand(stamp=0.0, service="controller", topic="uwb/fix", delay=1.0, jitter=0.0,
                                       loss=0.0))
    assert link.ideal
    assert table.apply(LinkCommand(stamp=0.0, service="estimator", topic="uwb/fix", delay=0.25, jitter=0.0, loss=0.0))
    assert table.link("uwb/fix") is link
    assert link.draw() == 0.25


def test_unknown_topic_is_refused() -> None:
    table = LinkTable("estimator", 0)
    with pytest.raises(ConfigError, match="uwb/fixx"):
        table.apply(LinkCommand(stamp=0.0, service="estimator", topic="uwb/fixx", delay=0.0, jitter=0.0, loss=0.0))


@pytest.mark.parametrize(("kwargs", "field"), [
    ({"delay": -0.1}, "delay"), ({"jitter": float("nan")}, "jitter"),
    ({"loss": 1.5}, "loss"), ({"delay": float("inf")}, "delay"),
])
def test_impossible_settings_name_the_field(kwargs: dict[str, float], field: str) -> None:
    with pytest.raises(ConfigError, match=field):
        LinkSettings(**kwargs)
