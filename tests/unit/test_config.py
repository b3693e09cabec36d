"""Loading a configuration refuses, at load and naming the link, a link no bus could apply."""

from __future__ import annotations

from pathlib import Path

import pytest

from uwbquad.common.config import LinkConfig, load_config
from uwbquad.common.errors import ConfigError
from uwbquad.common.keys import Topic


def _write(tmp_path: Path, links: str) -> Path:
    path = tmp_path / "stack.toml"
    path.write_text(f"seed = 3\n{links}")
    return path


def test_a_link_on_a_known_topic_loads(tmp_path: Path) -> None:
    cfg = load_config(_write(tmp_path, '[[links]]\nservice = "estimator"\ntopic = "uwb/fix"\ndelay = 0.05\n'))
    assert cfg.links == (LinkConfig("estimator", Topic.FIX.value, delay=0.05),)


@pytest.mark.parametrize(("service", "topic", "match"), [
    ("estimator", "uwb/fixx", r"link estimator<-uwb/fixx: topic must be one of .*'uwb/fix'"),
    ("estimator", "alive", r"link estimator<-alive: topic"),
    ("navigator", "uwb/fix", r"link navigator<-uwb/fix: service must be one of"),
])
def test_a_link_no_bus_could_apply_is_refused_at_load(tmp_path: Path, service: str, topic: str,
                                                       match: str) -> None:
    path = _write(tmp_path, f'[[links]]\nservice = "{service}"\ntopic = "{topic}"\ndelay = 0.05\n')
    with pytest.raises(ConfigError, match=match):
        load_config(path)
