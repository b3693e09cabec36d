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


# Issue 9, reproduction 8: fields each valid alone but nonsensical together (or beyond any sane
# range) were accepted; each is now a one-line ConfigError naming the fields.

@pytest.mark.parametrize(("toml", "match"), [
    ("[estimator]\nrate_hz = 5.0\n", r"^estimator\.rate_hz \(5 Hz\) must equal uwb\.rate_hz \(20 Hz\)"),
    ("[estimator]\np0 = 1e308\n", r"^estimator\.p0 must be in \[1e-12, 1e\+06\]"),
    ("[estimator]\nr_xy = 1e-300\n", r"^estimator\.r_xy must be in \[1e-12, 1e\+06\]"),
    ("[estimator]\nprocess_noise = [1e9, 1, 1, 1, 5, 2, 5, 2, 5, 2]\n", r"^estimator\.process_noise\[0\] must be"),
    ("[uwb]\nmax_residual = 1e-9\n",
     r"^uwb\.max_residual \(1e-09 m\) must be at least 3 x uwb\.range_noise_std \(0\.05 m\)"),
    ("[controller]\nreference = [1e6, 4.0, 0.0]\n",
     r"^controller\.reference \(1e\+06, 4\) m is outside the room \(room: x in \[-0\.5, 6\.5\] m"),
    ("[room]\nx = [0.0, 1.0]\n", r"^controller\.reference \(2, 4\) m is outside the room"),
    ("[bus]\nhealth_period = 1e-9\n", r"^bus\.health_period must be in \[0\.01, 60\] s"),
    ("[bus]\nhealth_period = 30.0\n", r"^bus\.health_period \(30 s\) must not exceed bus\.max_age \(10 s\)"),
    ("[plant]\nsubsteps = 20000\n", r"^plant\.substeps must be in \[1, 200\], got 20000"),
    ("[plant]\nrate_hz = 1e9\n", r"^plant\.rate_hz must be in \(0, 1000\] Hz"),
    ("[room]\nx = [3.0, 1.0]\n", r"^room\.x must be \[min, max\] with min < max"),
    ("[controller]\nu_max = [1.0, 0.1, 2.0]\n", r"^controller\.u_max\[0\] must be in \(0, 0\.610865\] rad"),
    ("[controller]\nr_input = [0.0, 10.0, 1.0]\n", r"^controller\.r_input\[0\] must be in \[1e-09, 1e\+09\]"),
    ("[uwb]\nmedian_window = 1000000000\n", r"^uwb\.median_window must be in \[0, 99\]"),
    ("[uwb]\nmode = \"tdoa\"\nslot_time = 1e-9\n", r"^uwb\.slot_period \(uwb\.slot_time.*must be >= 0\.0001 s"),
    ("[uwb]\nschedule = \"slot\"\nslot_time = 1e-9\n", r"^uwb\.slot_period \(uwb\.slot_time.*must be >= 0\.0001 s"),
    ("[uwb]\nmode = \"tdoa\"\nslot_time = 10.0\n",
     r"^estimator\.rate_hz \(20 Hz\) must equal the fix rate 1 / \(anchors x uwb\.slot_time\) \(0\.0166667 Hz, "
     r"6 anchors, uwb\.slot_time 10 s\)"),
    ("[uwb]\nschedule = \"slot\"\nslot_time = 0.004\n", r"^estimator\.rate_hz \(20 Hz\) must equal the fix rate"),
    ("[[vehicles]]\nid = \"low\"\nstart = [1.0, 1.0, -50.0]\nsetpoint = [1.5, 2.0, 0.0]\n",
     r"^vehicle low\.start z must be in \[0, 20\] m, got -50 m"),
    ("[[vehicles]]\nid = \"a\"\nstart = [1.0, 1.0, 1.0]\nsetpoint = [1.5, 2.0, 0.0]\n"
     "[[vehicles]]\nid = \"b\"\nstart = [1.0, 1.0, 1.0]\nsetpoint = [1.5, 2.0, 0.0]\n",
     r"^vehicles a and b: their starts are 0\.00 m apart, under the 0\.5 m vehicles keep apart"),
    ("[[vehicles]]\nid = \"a\"\nstart = [1.0, 1.0, 1.0]\nsetpoint = [3.0, 3.0, 0.0]\n"
     "[[vehicles]]\nid = \"b\"\nstart = [4.0, 4.0, 1.0]\nsetpoint = [3.2, 3.0, 1.0]\n",
     r"^vehicles a and b: their setpoints are 0\.20 m apart, under the 0\.5 m vehicles keep apart"),
    ("[plant]\ncmd_timeout = 1e9\n", r"^plant\.cmd_timeout must be in \(0, 60\] s"),
    ("[bus]\nmax_age = 5.0\n[[links]]\nservice = \"estimator\"\ntopic = \"uwb/fix\"\ndelay = 4.0\njitter = 1.0\n",
     r"^link estimator<-uwb/fix\.delay \+ 3 x jitter \(7 s\) must be below bus\.max_age \(5 s\)"),
])
def test_a_configuration_nonsensical_across_fields_is_one_line_naming_them(
        tmp_path: Path, toml: str, match: str) -> None:
    with pytest.raises(ConfigError, match=match) as err:
        load_config(_write(tmp_path, toml))
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("uwb", ['mode = "tdoa"', 'schedule = "slot"'])
def test_a_slot_time_whose_fix_rate_is_the_estimator_rate_loads(tmp_path: Path, uwb: str) -> None:
    cfg = load_config(_write(tmp_path, f"[uwb]\n{uwb}\nslot_time = 0.01\n[estimator]\nrate_hz = 16.6667\n"))
    assert cfg.uwb.fix_rate_hz == pytest.approx(1.0 / (6 * 0.01))


def test_the_defaults_and_a_room_given_explicitly_load(tmp_path: Path) -> None:
    cfg = load_config(_write(tmp_path, "[room]\nx = [-10.0, 10.0]\ny = [-10.0, 10.0]\n"
                                       "[controller]\nreference = [9.0, -9.0, 0.0]\n"))
    assert cfg.room_box == (-10.0, 10.0, -10.0, 10.0)
    assert load_config(_write(tmp_path, "")).room_box == (-0.5, 6.5, -1.0, 7.0)  # anchors + 0.5 m


EXAMPLES = sorted((Path(__file__).parents[2] / "examples").glob("*.toml"))


@pytest.mark.parametrize("path", EXAMPLES, ids=[p.name for p in EXAMPLES])
def test_every_shipped_example_configuration_loads_and_changes_the_defaults(path: Path) -> None:
    from uwbquad.common.config import StackConfig

    assert load_config(path) != StackConfig()


def test_the_tdoa_example_flies_tdoa() -> None:
    from uwbquad.common.vocabulary import UwbMode

    assert load_config(Path(__file__).parents[2] / "examples" / "tdoa.toml").uwb.mode == UwbMode.TDOA
