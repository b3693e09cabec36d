"""The dashboard's state model on the deterministic transport: the real four services fly on a SimLoop,
the model listens on a bus of its own, and its commands go out on that bus to the services that own
them. No browser and no viser: what the page shows is what these tests read from the model."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import msgspec
import numpy as np
import pytest
import scipy.special

from uwbquad.common.bus.sim_bus import SimBus, SimLoop
from uwbquad.common.config import AnchorConfig, LinkConfig, StackConfig
from uwbquad.common.errors import ConfigError
from uwbquad.common.keys import Keys, Topic
from uwbquad.common.messages import (
    AnchorCommand,
    AnchorLayout,
    Estimate,
    EstimatorCommand,
    LinkCommand,
    RangeSet,
    ServiceHealth,
    Setpoint,
    TdoaSet,
)
from uwbquad.common.model import N_MEAS
from uwbquad.common.vocabulary import EstimatorKind, RangingSchedule, ServiceName, UwbMode
from uwbquad.dashboard.panels import gate_note, services_table
from uwbquad.dashboard.scene import RAY_LOS, RAY_NLOS, AnchorState
from uwbquad.dashboard.state import (
    PLOT_COLUMNS,
    PLOT_WINDOW,
    WIDGET_HOLD,
    DashboardState,
    EstimatorRequest,
    LinkRequest,
    NlosRequest,
    OcclusionRequest,
    SetpointRequest,
    anchor_widget,
    rejected,
)
from uwbquad.services.graph import SERVICE_NAMES, build_service

START = 1000.0  # s of bus time at which the mission starts: the page must not show this number
COL = {name: i for i, name in enumerate(PLOT_COLUMNS)}


def quiet_config(**uwb: object) -> StackConfig:
    """The default stack without the scheduled occlusion of anchor 2 (tests occlude anchors themselves),
    flying the paper's MCC-KF."""
    cfg = StackConfig()
    # The paper's MCC-KF, as these tests were written for (the stack's default is range_mcc).
    return replace(cfg, uwb=replace(cfg.uwb, occlusion_schedule=(), **uwb),  # type: ignore[arg-type]
                   estimator=replace(cfg.estimator, kind=EstimatorKind.MCC_KF))


@dataclass
class Seen:
    """Everything published on the command topics and the estimates, as another subscriber saw them."""

    anchor_cmds: list[AnchorCommand] = field(default_factory=list)
    link_cmds: list[LinkCommand] = field(default_factory=list)
    setpoints: list[Setpoint] = field(default_factory=list)
    estimator_cmds: list[EstimatorCommand] = field(default_factory=list)
    estimates: list[Estimate] = field(default_factory=list)

    def commands(self) -> int:
        return len(self.anchor_cmds) + len(self.link_cmds) + len(self.setpoints) + len(self.estimator_cmds)


@dataclass
class Mission:
    loop: SimLoop
    bus: SimBus      # the dashboard's
    state: DashboardState
    seen: Seen
    buses: dict[str, SimBus]

    def fly(self, seconds: float) -> None:
        self.loop.run_for(seconds)

    @property
    def now(self) -> float:
        return self.loop.now


def start_mission(cfg: StackConfig, *, service_cfg: StackConfig | None = None, time_scale: float = 1.0) -> Mission:
    """The four services (built from service_cfg, default cfg) starting at bus time START, the
    dashboard's model on its own bus (from cfg), and a recorder of the command topics."""
    keys = Keys(cfg.root, cfg.vehicle)
    loop = SimLoop(cfg.seed, mission_start=START)
    loop.run_until(START)
    flown = service_cfg or cfg
    buses = {name: loop.bus(name, keys, links=flown.links, bus_cfg=flown.bus) for name in SERVICE_NAMES}
    for name in SERVICE_NAMES:
        build_service(name, buses[name], flown)
    seen = Seen()
    rec = loop.bus("recorder", keys, bus_cfg=cfg.bus)
    rec.subscribe(Topic.ANCHOR_CMD, AnchorCommand, seen.anchor_cmds.append)
    rec.subscribe(Topic.LINK_CMD, LinkCommand, seen.link_cmds.append)
    rec.subscribe(Topic.SETPOINT, Setpoint, seen.setpoints.append)
    rec.subscribe(Topic.ESTIMATOR_CMD, EstimatorCommand, seen.estimator_cmds.append)
    rec.subscribe(Topic.ESTIMATE, Estimate, seen.estimates.append)
    bus = loop.bus("dashboard", keys, links=cfg.links, bus_cfg=cfg.bus)
    state = DashboardState(cfg, mission_start=START, time_scale=time_scale)
    state.attach(bus)
    return Mission(loop, bus, state, seen, buses)


def wait_until(m: Mission, done: Callable[[], bool], seconds: float, step: float = 0.05) -> None:
    """Fly until done() or `seconds` of simulated time; fail naming what did not happen."""
    end = m.now + seconds
    while not done():
        assert m.now < end, f"not within {seconds} s of simulated time"
        m.fly(step)


def test_a_flight_fills_the_latest_messages_rows_and_trails_counted_in_mission_time() -> None:
    cfg = quiet_config()
    m = start_mission(cfg)
    trail_lengths = []
    for _ in range(20):
        m.fly(0.2)
        frame = m.state.scene_frame()
        trail_lengths.append(frame.truth_trail.shape[0])
    s = m.state
    assert s.truth is not None and s.estimate is not None and s.ranges is not None and s.layout is not None
    rows = s.plot_rows()
    assert rows.shape[1] == len(PLOT_COLUMNS) and rows.shape[0] > 40
    t = rows[:, COL["t"]]
    assert t[0] > 0.0 and t[-1] <= 4.0 and np.all(np.diff(t) > 0)  # seconds since START, not bus time
    assert np.all(rows[:, COL["ref_x"]] == cfg.controller.reference[0])
    err = np.hypot(rows[:, COL["est_x"]] - rows[:, COL["truth_x"]], rows[:, COL["est_y"]] - rows[:, COL["truth_y"]])
    np.testing.assert_allclose(rows[:, COL["error"]], err)
    assert not s.rows_changed
    # One trail point per scene frame while the vehicle moves; the ghost is drawn at the true height.
    assert trail_lengths == list(range(1, 21))
    assert frame.estimate_position is not None and frame.truth_position is not None
    assert frame.estimate_position[2] == frame.truth_position[2]
    assert set(frame.anchor_states) == {a.id for a in cfg.uwb.anchors}
    assert AnchorState.UNKNOWN not in frame.anchor_states.values()  # every anchor has been ranged


def test_the_header_reads_seconds_since_the_mission_start_not_the_bus_clock() -> None:
    m = start_mission(quiet_config())
    m.fly(3.0)
    header = m.state.status_lines(m.now)
    assert header[0].startswith("**mission time** 3.0 s · **estimator** mcc_kf")
    assert str(int(START)) not in " ".join(header)
    assert m.state.mission_time(START + 12.5) == 12.5


def test_the_plots_keep_the_last_window_of_mission_time() -> None:
    m = start_mission(quiet_config())
    m.fly(PLOT_WINDOW + 5.0)
    t = m.state.plot_rows()[:, COL["t"]]
    assert t[-1] - t[0] <= PLOT_WINDOW and t[-1] > PLOT_WINDOW


def test_occluding_an_anchor_keeps_its_reported_nlos_and_the_layout_brings_the_page_in_line() -> None:
    cfg = quiet_config()
    m = start_mission(cfg)
    m.fly(1.5)
    s = m.state
    anchor = 1
    # A partial command: only the occlusion goes out, so the anchor keeps what the UWB service has.
    s.request(OcclusionRequest(anchor, True), origin="page", now=m.now)
    assert s.drain(m.bus) == []
    m.fly(0.01)
    (sent,) = m.seen.anchor_cmds
    assert (sent.anchor_id, sent.occluded) == (anchor, True)
    assert (sent.nlos_bias, sent.nlos_spread, sent.nlos_dropout, sent.heavy_tail) == (None, None, None, None)
    assert s.status_text().startswith(f"t {m.now - START - 0.01:.1f} s · Sent: occlude anchor {anchor}")

    wait_until(m, lambda: s.anchor_occluded[anchor], 2.0)
    # While the person's change is held, the layout does not set that checkbox; the others it does.
    update = s.take_layout_update(m.now)
    assert update is not None and anchor not in update.occlusion and update.occlusion[0] is False
    assert s.take_layout_update(m.now) is None  # once per layout
    m.fly(WIDGET_HOLD + 1.0)
    update = s.take_layout_update(m.now)
    assert update is not None and update.occlusion[anchor] is True and not update.room
    assert s.anchor_states()[anchor] in (AnchorState.OCCLUDED, AnchorState.DROPPED)
    assert s.status_lines(m.now)[1].startswith(f"**anchors occluded** {anchor} ·")


def test_a_person_changing_the_estimator_holds_the_dropdown_until_the_service_reports_it() -> None:
    m = start_mission(quiet_config(), time_scale=2.0)
    m.fly(1.5)
    s = m.state
    assert s.estimator_to_show(m.now) == "MCC-KF"
    s.request(EstimatorRequest(EstimatorKind.GATED_KF, 3.0, "switch"), now=m.now)
    assert s.estimator_to_show(m.now) is None  # the person's choice is not overwritten meanwhile
    s.drain(m.bus)
    wait_until(m, lambda: s.estimate is not None and s.estimate.estimator == EstimatorKind.GATED_KF, 1.0)
    assert s.estimator_to_show(m.now) is None
    m.fly(WIDGET_HOLD * 2.0)  # the hold is wall time: WIDGET_HOLD s of wall are 2 WIDGET_HOLD s of bus
    assert s.estimator_to_show(m.now) == "gated KF"
    assert [(c.kind, c.sigma, c.reset) for c in m.seen.estimator_cmds] == [("gated_kf", 3.0, False)]


def test_impossible_requests_are_refused_with_the_reason_and_nothing_is_published() -> None:
    m = start_mission(quiet_config())
    m.fly(1.5)
    s = m.state
    s.request(LinkRequest(-0.05, 0.0, 0.0), origin="page A")
    s.request(SetpointRequest(s.bounds.x_max + 1.0, 3.0, 0.0), origin="page B")
    s.request(EstimatorRequest(EstimatorKind.KF, 0.0, "sigma"), origin="page A", now=m.now)
    refusals = s.drain(m.bus)
    assert [(r.origin, r.restore) for r in refusals] == [("page A", None), ("page B", None), ("page A", "estimator")]
    assert refusals[0].reason.startswith("link delay must be in [0, 5] s")
    assert "outside the room" in refusals[1].reason
    assert "estimator sigma must be in [1e-06, 1e+12]" in refusals[2].reason
    # The refused estimator request leaves the dropdown to show what the service runs, at once.
    assert s.estimator_to_show(m.now) == "MCC-KF"
    text = s.status_text()
    assert text.count("**Refused:**") == 3 and "link delay must be in [0, 5] s" in text
    # A valid command afterwards is the only one anyone hears.
    s.request(LinkRequest(0.02, 0.0, 0.0))
    assert s.drain(m.bus) == []
    m.fly(0.5)
    assert [(c.service, c.topic, c.delay) for c in m.seen.link_cmds] == [("estimator", Topic.FIX.value, 0.02)]
    assert m.seen.commands() == 1 and (s.sent, s.refused) == (1, 3)


def test_a_setpoint_request_moves_the_reference_the_page_draws() -> None:
    m = start_mission(quiet_config())
    m.fly(1.0)
    m.state.request(SetpointRequest(3.5, 2.5, 0.25))
    m.state.drain(m.bus)
    m.fly(0.1)
    assert [sp.reference for sp in m.seen.setpoints] == [[3.5, 2.5, 0.25]]
    assert m.state.reference == (3.5, 2.5, 0.25)  # from the bus, as any setpoint
    assert m.state.scene_frame().reference == (3.5, 2.5, 0.25)


def test_nlos_settings_go_to_every_anchor_each_keeping_its_occlusion() -> None:
    cfg = quiet_config(occluded=(2,))
    m = start_mission(cfg)
    m.fly(1.5)
    s = m.state
    s.request(NlosRequest(0.8, 0.2, 0.1, True))
    s.drain(m.bus)
    m.fly(0.01)
    assert [(c.anchor_id, c.occluded, c.nlos_bias, c.heavy_tail) for c in m.seen.anchor_cmds] == [
        (a.id, None, 0.8, True) for a in cfg.uwb.anchors]
    wait_until(m, lambda: s.anchor_nlos(0) == (0.8, 0.2, 0.1), 2.0)
    assert s.anchor_occluded == {a.id: a.id == 2 for a in cfg.uwb.anchors}
    # Toggling an anchor afterwards keeps those settings, heavy tail included (the layout carries it).
    s.request(OcclusionRequest(0, True))
    s.drain(m.bus)
    wait_until(m, lambda: s.anchor_occluded[0], 2.0)
    layout = s.layout
    assert layout is not None
    i = layout.anchor_ids.index(0)
    assert (layout.nlos_bias[i], layout.nlos_spread[i], layout.heavy_tail[i]) == (0.8, 0.2, True)


def test_an_anchor_the_uwb_service_reports_beyond_the_configuration_joins_the_page() -> None:
    cfg = quiet_config()
    extra = AnchorConfig(id=7, position=(10.0, 3.0, 2.0))
    flown = replace(cfg, uwb=replace(cfg.uwb, anchors=(*cfg.uwb.anchors, extra)))
    m = start_mission(cfg, service_cfg=flown)
    s = m.state
    assert 7 not in s.anchor_positions
    m.fly(0.5)
    update = s.take_layout_update(m.now)
    assert update is not None and update.room and update.occlusion[7] is False
    np.testing.assert_array_equal(s.anchor_positions[7], extra.position)
    assert s.bounds.x_max == 10.5  # the room grows to take it in (and setpoints there are accepted)
    s.request(SetpointRequest(10.0, 3.0, 0.0))
    assert s.drain(m.bus) == []


def test_the_gate_report_counts_what_the_gate_of_the_gated_kf_did() -> None:
    cfg = quiet_config()
    cfg = replace(cfg, estimator=replace(cfg.estimator, kind=EstimatorKind.GATED_KF))
    m = start_mission(cfg)
    s = m.state
    before = s.gate_report()
    assert before.steps == 0 and before.largest_nis is None
    assert "No KF or gated-KF estimate seen yet" in gate_note(before)
    # The gate is the chi-square quantile of the gated KF's probability on the N_MEAS measurements.
    assert before.threshold == pytest.approx(scipy.special.chdtri(N_MEAS, 1.0 - cfg.estimator.gate_probability))
    m.fly(5.0)
    est = m.seen.estimates
    g = s.gate_report()
    assert g.steps == len(est) > 50
    assert g.above == sum(e.nis > g.threshold for e in est)
    assert g.gated_out == sum(not e.accepted for e in est)
    assert g.largest_nis == max(e.nis for e in est)
    if g.above == 0:
        assert "the gate has not fired" in gate_note(g)
    # A fix far off: above the gate and gated out; an MCC-KF estimate is not the gate's statistic.
    far = 2.0 * max(g.largest_nis or 0.0, g.threshold)  # above the gate and above anything seen
    s.on_estimate(msgspec.structs.replace(est[-1], nis=far, accepted=False))
    s.on_estimate(msgspec.structs.replace(est[-1], estimator=EstimatorKind.MCC_KF, nis=2.0 * far))
    after = s.gate_report()
    assert (after.steps, after.above, after.gated_out, after.largest_nis) == (g.steps + 1, g.above + 1,
                                                                              g.gated_out + 1, far)
    assert "the gate has not fired" not in gate_note(after)


def test_service_rows_follow_the_nodes_liveliness_and_show_what_each_rejected() -> None:
    cfg = quiet_config()
    # The dashboard's own fix link loses everything: emulated loss is counted but not "rejected".
    cfg = replace(cfg, links=(LinkConfig(service="dashboard", topic=Topic.FIX.value, loss=1.0),))
    m = start_mission(cfg)
    m.fly(1.5)
    m.loop.inject(Topic.TRUTH, b"\xc1")  # garbage: every truth subscriber drops it
    m.fly(1.5)
    rows = {r.name: r for r in m.state.service_rows(m.now)}
    assert list(rows) == [*ServiceName, "dashboard", "recorder"]  # the graph's order, then the rest
    assert {r.status for r in rows.values()} == {"alive"}
    dash = rows["dashboard"]
    assert dash.health is not None and dash.health.dropped[f"{Topic.FIX.value}/link_loss"] > 10
    assert dash.rejected == 1 and ("truth/garbage", 1) in dash.top_drops
    assert rows["uwb"].rejected == 1 and rows["plant"].rejected == 0
    assert "| dashboard | alive |" in services_table(list(rows.values()))

    m.buses["controller"].close()  # its liveliness token goes with it
    m.fly(0.1)
    assert {r.name: r.status for r in m.state.service_rows(m.now)}["controller"] == "gone"


def test_without_liveliness_a_service_counts_as_alive_while_its_health_arrives() -> None:
    cfg = quiet_config()
    m = start_mission(cfg)
    # A second model fed only the health messages (as from a node whose liveliness it never heard).
    health_only = DashboardState(cfg, mission_start=START)
    m.bus.subscribe(Topic.HEALTH, ServiceHealth, lambda h: health_only.on_health(h, m.now), service="*")
    m.fly(2.5)
    assert {r.status for r in health_only.service_rows(m.now)} == {"alive (health)"}
    m.buses["controller"].close()  # no more health from it
    m.fly(3.0 * cfg.bus.health_period + 1.5)
    rows = {r.name: r.status for r in health_only.service_rows(m.now)}
    assert (rows["controller"], rows["plant"]) == ("silent", "alive (health)")
    health_only.on_liveliness("plant", False)  # liveliness, once heard, decides
    assert {r.name: r.status for r in health_only.service_rows(m.now)}["plant"] == "gone"


def test_rejected_counts_every_reason_but_emulated_link_loss() -> None:
    assert rejected({"uwb/fix/link_loss": 7, "truth/garbage": 2, "imu/stale_stamp": 1}) == 3
    assert rejected({}) == 0


def test_the_model_refuses_a_mission_start_or_time_scale_that_is_not_a_number() -> None:
    with pytest.raises(ConfigError, match="mission_start"):
        DashboardState(StackConfig(), mission_start=math.nan)
    with pytest.raises(ConfigError, match="time_scale"):
        DashboardState(StackConfig(), mission_start=0.0, time_scale=0.0)


def test_requests_are_safe_to_queue_from_other_threads() -> None:
    import threading

    m = start_mission(quiet_config())
    m.fly(1.0)
    s = m.state
    def person(anchor: int) -> None:
        for _ in range(50):
            s.request(OcclusionRequest(anchor, True), now=m.now)

    threads = [threading.Thread(target=person, args=(i,)) for i in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert s.drain(m.bus) == [] and s.sent == 200 and not s.pending()
    assert all(s.held(anchor_widget(i), m.now) for i in range(4))


def test_a_lost_position_is_the_first_line_of_the_header_in_red_and_the_estimators_health_says_so() -> None:
    from uwbquad.common.config import OcclusionEvent
    from uwbquad.dashboard.state import POSITION_LOST_MARK

    cfg = quiet_config()
    blind = replace(cfg, uwb=replace(cfg.uwb, nlos_dropout=1.0, occlusion_schedule=tuple(
        OcclusionEvent(t=2.0, anchor_id=a.id) for a in cfg.uwb.anchors)))
    m = start_mission(cfg, service_cfg=blind)
    m.fly(1.5)
    assert m.state.position_alarm() is None
    wait_until(m, lambda: m.state.position_alarm() is not None, 2.0)
    assert m.state.status_lines(m.now)[0].startswith(f"{POSITION_LOST_MARK} **POSITION LOST**")
    wait_until(m, lambda: "POSITION LOST" in getattr(m.state.health.get("estimator"), "state", ""), 3.0)


def test_the_range_estimators_anchor_health_is_shown_beside_each_anchor_only_while_it_runs() -> None:
    cfg = quiet_config()
    cfg = replace(cfg, estimator=replace(cfg.estimator, kind=EstimatorKind.RANGE_MCC))
    m = start_mission(cfg)
    m.fly(1.0)
    before = m.state.anchor_health_labels()
    assert set(before) == {a.id for a in cfg.uwb.anchors} and not any("NLOS" in t for t in before.values())
    m.bus.publish(Topic.ANCHOR_CMD, AnchorCommand(stamp=m.now, anchor_id=2, occluded=True, nlos_bias=0.6,
                                                  nlos_spread=0.0, nlos_dropout=0.0))
    wait_until(m, lambda: m.state.anchor_health is not None and m.state.anchor_health.nlos[2], 20.0)
    labels = m.state.anchor_health_labels()
    assert set(labels) == {a.id for a in cfg.uwb.anchors}
    assert "NLOS" in labels[2] and not any("NLOS" in labels[a] for a in labels if a != 2)
    assert labels[0].startswith("w ") and "bias" in labels[0]
    # Another estimator's estimates make the range estimator's health stale: not shown.
    m.bus.publish(Topic.ESTIMATOR_CMD, EstimatorCommand(stamp=m.now, kind=EstimatorKind.MCC_KF, sigma=3.0,
                                                        reset=False))
    wait_until(m, lambda: m.state.estimate is not None and m.state.estimate.estimator == "mcc_kf", 5.0)
    assert m.state.anchor_health_labels() == {}


def test_one_range_per_slot_keeps_every_anchors_latest_range_on_the_page() -> None:
    cfg = quiet_config(schedule=RangingSchedule.SLOT)
    m = start_mission(cfg)
    m.fly(1.0)
    s = m.state
    assert s.ranges is not None and sorted(s.ranges.anchor_ids) == sorted(a.id for a in cfg.uwb.anchors)
    states = s.anchor_states()
    assert set(states.values()) <= {AnchorState.LOS, AnchorState.DROPPED}  # never "no ranges yet" again
    s.on_ranges(RangeSet(stamp=m.now, anchor_ids=[3], ranges=[0.0], valid=[False], nlos=[False]))
    assert s.anchor_states()[3] == AnchorState.DROPPED
    assert s.ranges is not None and len(s.ranges.anchor_ids) == len(cfg.uwb.anchors)


def test_in_tdoa_mode_every_pairs_anchors_get_rays_and_the_occluded_anchor_is_marked() -> None:
    cfg = quiet_config(mode=UwbMode.TDOA, occluded=(2,), nlos_dropout=0.0, range_dropout=0.0)
    m = start_mission(cfg)
    m.fly(1.0)
    s = m.state
    ids = [a.id for a in cfg.uwb.anchors]
    assert s.ranges is None and s.tdoa is not None and s.measured is s.tdoa
    # One slot's pair per set; the page keeps each consecutive pair's latest.
    assert sorted(zip(s.tdoa.anchor_i, s.tdoa.anchor_j, strict=True)) == sorted(
        (ids[k - 1], ids[k]) for k in range(len(ids)))
    frame = s.scene_frame()
    assert frame.rays is not None and frame.truth_position is not None
    points, colours = frame.rays
    assert points.shape == (len(ids), 2, 3) and np.allclose(points[:, 1], frame.truth_position)
    colour_of = {a: tuple(c[0]) for p, c in zip(points[:, 0], colours, strict=True)
                 for a in ids if np.allclose(s.anchor_positions[a], p)}
    assert colour_of[2] == RAY_NLOS and {c for a, c in colour_of.items() if a != 2} == {RAY_LOS}
    assert frame.anchor_states[2] == AnchorState.OCCLUDED
    assert {st for a, st in frame.anchor_states.items() if a != 2} == {AnchorState.LOS}
    # A new pair replaces only its own: anchor 3 missed, so both its pairs are invalid.
    i3 = ids.index(3)
    for i, j in ((ids[i3 - 1], 3), (3, ids[(i3 + 1) % len(ids)])):
        s.on_tdoa(TdoaSet(stamp=m.now, anchor_i=[i], anchor_j=[j], differences=[0.0], valid=[False], nlos=[False]))
    assert s.tdoa is not None and len(s.tdoa.anchor_i) == len(ids)
    assert s.anchor_states()[3] == AnchorState.DROPPED
    assert s.anchor_states()[ids[(i3 + 1) % len(ids)]] == AnchorState.LOS  # its other pair is valid


def _layout(ids: list[int]) -> AnchorLayout:
    n = len(ids)
    return AnchorLayout(stamp=0.0, anchor_ids=ids, positions=[float(v) for a in ids for v in (a, 0.0, 2.0)],
                        occluded=[False] * n, nlos_bias=[0.0] * n, nlos_spread=[0.0] * n, nlos_dropout=[0.0] * n,
                        heavy_tail=[False] * n)


def _ring(state: DashboardState, ids: list[int], nlos: set[int]) -> None:
    """One TDoA cycle over `ids` as the UWB service pairs them (slot k: anchor k-1 to k), one set a
    slot; a pair is NLOS when either of its anchors is in `nlos`."""
    for k, j in enumerate(ids):
        i = ids[k - 1]
        state.on_tdoa(TdoaSet(stamp=0.0, anchor_i=[i], anchor_j=[j], differences=[0.1], valid=[True],
                              nlos=[i in nlos or j in nlos]))


@pytest.mark.parametrize("new_ids", [[1, 2, 3, 4, 5], [1, 2, 3, 4, 5, 6, 7]], ids=["anchor gone", "anchor added"])
def test_after_a_layout_change_the_old_layouts_tdoa_pairs_no_longer_colour_the_anchors(new_ids: list[int]) -> None:
    """The pairs follow the layout's order (a ring): a changed layout leaves pairs of the old ring, e.g.
    (6, 1), which the UWB service no longer measures; their last reception must not hide that anchor
    1 is now occluded in both of its pairs."""
    s = DashboardState(quiet_config(mode=UwbMode.TDOA), mission_start=START)
    s.on_layout(_layout([1, 2, 3, 4, 5, 6]))
    _ring(s, [1, 2, 3, 4, 5, 6], nlos=set())
    assert s.anchor_states()[1] == AnchorState.LOS
    s.on_layout(_layout(new_ids))
    _ring(s, new_ids, nlos={1})
    assert s.tdoa is not None and len(s.tdoa.anchor_i) == len(new_ids)
    assert s.anchor_states()[1] == AnchorState.OCCLUDED
    s.on_layout(_layout(new_ids))  # the same layout again (the UWB service repeats it): pairs kept
    assert s.tdoa is not None and len(s.tdoa.anchor_i) == len(new_ids)


def test_a_tdoa_pair_naming_an_anchor_not_in_the_layout_is_dropped_and_counted() -> None:
    cfg = quiet_config(mode=UwbMode.TDOA, range_dropout=0.0)
    m = start_mission(cfg)
    m.fly(1.0)
    s = m.state
    ids = [a.id for a in cfg.uwb.anchors]
    stranger = max(ids) + 100
    m.buses[ServiceName.UWB].publish(Topic.TDOA, TdoaSet(
        stamp=m.now, anchor_i=[stranger, ids[0]], anchor_j=[ids[0], stranger + 1], differences=[0.1, 0.2],
        valid=[True, True], nlos=[False, False]))
    m.fly(0.1)
    assert m.bus.drop_counts().get(f"{Topic.TDOA.value}/unknown_anchor") == 2
    assert s.tdoa is not None and not {stranger, stranger + 1} & {*s.tdoa.anchor_i, *s.tdoa.anchor_j}
    frame = s.scene_frame()
    assert frame.rays is not None and frame.rays[0].shape == (len(ids), 2, 3)


def test_a_tdoa_pair_repeated_within_a_set_is_kept_once_and_counted() -> None:
    """A forged set naming a pair twice: its copy would be a row that no later set updates (each
    updates one row per pair), its stale reception holding both anchors valid after they drop out."""
    cfg = quiet_config(mode=UwbMode.TDOA)
    m = start_mission(cfg)
    s = m.state
    ids = [a.id for a in cfg.uwb.anchors]
    a, b = ids[0], ids[1]
    m.buses[ServiceName.UWB].publish(Topic.TDOA, TdoaSet(
        stamp=m.now, anchor_i=[a, a], anchor_j=[b, b], differences=[0.1, 0.1], valid=[True, True],
        nlos=[False, False]))
    m.fly(0.01)
    assert m.bus.drop_counts().get(f"{Topic.TDOA.value}/repeated") == 1
    assert s.tdoa is not None and list(zip(s.tdoa.anchor_i, s.tdoa.anchor_j, strict=True)).count((a, b)) == 1
    s.on_tdoa(TdoaSet(stamp=m.now, anchor_i=[b], anchor_j=[ids[2]], differences=[0.1], valid=[True], nlos=[False]))
    s.on_tdoa(TdoaSet(stamp=m.now, anchor_i=[a], anchor_j=[b], differences=[0.0], valid=[False], nlos=[False]))
    s.on_tdoa(TdoaSet(stamp=m.now, anchor_i=[ids[-1]], anchor_j=[a], differences=[0.0], valid=[False],
                      nlos=[False]))
    assert s.anchor_states()[a] == AnchorState.DROPPED


def test_a_range_of_an_anchor_not_in_the_layout_or_named_twice_is_dropped_and_counted() -> None:
    cfg = quiet_config(range_dropout=0.0)
    m = start_mission(cfg)
    m.fly(0.5)
    s = m.state
    ids = [a.id for a in cfg.uwb.anchors]
    stranger = max(ids) + 100
    m.buses[ServiceName.UWB].publish(Topic.RANGES, RangeSet(
        stamp=m.now, anchor_ids=[stranger, ids[0], ids[0]], ranges=[1.0, 2.0, 3.0], valid=[True] * 3,
        nlos=[False] * 3))
    m.fly(0.01)
    counts = m.bus.drop_counts()
    assert counts.get(f"{Topic.RANGES.value}/unknown_anchor") == 1
    assert counts.get(f"{Topic.RANGES.value}/repeated") == 1
    assert s.ranges is not None and stranger not in s.ranges.anchor_ids
    assert sorted(s.ranges.anchor_ids) == sorted(ids)
