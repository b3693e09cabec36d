"""The dashboard's GUI: controls (left), live plots (right) and the services table.

Widgets are only built and read here; what a change does is decided by the Dashboard, which hands
every command to the bus thread. Labels are stable: tests and people find controls by them
("occlude anchor 2", "Move setpoint", "estimator").
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
import viser
from viser import uplot

from uwbquad.common.config import StackConfig
from uwbquad.common.messages import ServiceHealth
from uwbquad.common.vocabulary import EstimatorKind

# Dropdown labels of the estimator kinds.
KIND_LABELS = {str(k): k.label for k in EstimatorKind}
LABEL_KINDS = {v: k for k, v in KIND_LABELS.items()}

NOT_COUNTED_AS_REJECTED = ("link_loss",)  # emulated link loss is not a rejected message
MAX_REASONS = 4  # "topic/reason" counters listed per service


def occlude_label(anchor_id: int) -> str:
    return f"occlude anchor {anchor_id}"


@dataclass
class Controls:
    setpoint_x: viser.GuiNumberHandle[float]
    setpoint_y: viser.GuiNumberHandle[float]
    setpoint_psi: viser.GuiNumberHandle[float]
    move_setpoint: viser.GuiButtonHandle
    estimator: viser.GuiDropdownHandle[str]
    sigma: viser.GuiNumberHandle[float]
    apply_sigma: viser.GuiButtonHandle
    reset_estimator: viser.GuiButtonHandle
    anchors_folder: viser.GuiFolderHandle
    occlude: dict[int, viser.GuiCheckboxHandle]
    nlos_bias: viser.GuiNumberHandle[float]
    nlos_spread: viser.GuiNumberHandle[float]
    nlos_dropout: viser.GuiNumberHandle[float]
    heavy_tail: viser.GuiCheckboxHandle
    apply_nlos: viser.GuiButtonHandle
    link_delay: viser.GuiNumberHandle[float]
    link_jitter: viser.GuiNumberHandle[float]
    link_loss: viser.GuiNumberHandle[float]
    apply_link: viser.GuiButtonHandle


def build_controls(gui: viser.GuiApi, cfg: StackConfig, link: tuple[float, float, float]) -> Controls:
    """The control folders, initialised from the stack configuration; link = (delay s, jitter s, loss)."""
    ref = cfg.controller.reference
    with gui.add_folder("Setpoint"):
        sx = gui.add_number("setpoint x (m)", float(ref[0]), step=0.01)
        sy = gui.add_number("setpoint y (m)", float(ref[1]), step=0.01)
        spsi = gui.add_number("setpoint psi (rad)", float(ref[2]), step=0.01)
        move = gui.add_button("Move setpoint")
    with gui.add_folder("Estimator"):
        est = gui.add_dropdown("estimator", tuple(KIND_LABELS.values()),
                               initial_value=KIND_LABELS[cfg.estimator.kind])
        sigma = gui.add_number("MCC sigma", float(cfg.estimator.sigma), step=0.1,
                               hint="kernel size of the MCC-KF on the R^-1-weighted innovation norm")
        apply_sigma = gui.add_button("Apply sigma")
        reset = gui.add_button("Reset estimator")
    anchors = gui.add_folder("UWB anchors")
    with anchors:
        occlude = {a.id: gui.add_checkbox(occlude_label(a.id), a.id in cfg.uwb.occluded)
                   for a in cfg.uwb.anchors}
        bias = gui.add_number("NLOS bias (m)", float(cfg.uwb.nlos_bias), step=0.01)
        spread = gui.add_number("NLOS spread (m)", float(cfg.uwb.nlos_spread), step=0.01)
        dropout = gui.add_number("NLOS dropout", float(cfg.uwb.nlos_dropout), step=0.01,
                                 hint="extra probability that an occluded anchor's range is missing")
        heavy = gui.add_checkbox("heavy-tailed NLOS", bool(cfg.uwb.nlos_heavy_tail),
                                 hint="draw the NLOS excess from a Student-t instead of a Gaussian")
        apply_nlos = gui.add_button("Apply NLOS settings")
    with gui.add_folder("Link: UWB fix to estimator"):
        delay = gui.add_number("link delay (s)", float(link[0]), step=0.001)
        jitter = gui.add_number("link jitter (s)", float(link[1]), step=0.001)
        loss = gui.add_number("link loss", float(link[2]), step=0.01)
        apply_link = gui.add_button("Apply link")
    return Controls(sx, sy, spsi, move, est, sigma, apply_sigma, reset, anchors, occlude, bias, spread,
                    dropout, heavy, apply_nlos, delay, jitter, loss, apply_link)


def add_occlude_checkbox(gui: viser.GuiApi, controls: Controls, anchor_id: int, occluded: bool) -> None:
    """A checkbox for an anchor the UWB service reports but the configuration did not list."""
    with controls.anchors_folder:
        controls.occlude[anchor_id] = gui.add_checkbox(occlude_label(anchor_id), occluded)


# Plots: each is (title, series labels and colours); x is bus time in s.
_PLOTS: dict[str, tuple[str, tuple[tuple[str, str], ...]]] = {
    "x": ("x (m)", (("reference", "#e0a000"), ("truth", "#333340"), ("estimate", "#3c78e6"))),
    "y": ("y (m)", (("reference", "#e0a000"), ("truth", "#333340"), ("estimate", "#3c78e6"))),
    "error": ("estimation error |(x, y) est - truth| (m)", (("error", "#d03030"),)),
    "weight": ("MCC weight L_k", (("L_k", "#2a9a50"),)),
    "nis": ("innovation size (nis)", (("nis", "#9040c0"),)),
}


class Plots:
    """uPlot charts of x, y, estimation error, L_k and nis against bus time (s since the first estimate)."""

    def __init__(self, gui: viser.GuiApi) -> None:
        self.handles: dict[str, viser.GuiUplotHandle] = {}
        empty = np.zeros(2)
        for key, (title, series) in _PLOTS.items():
            specs = (uplot.Series(label="t (s) since the first estimate"),
                     *(uplot.Series(label=label, stroke=colour, width=1.5) for label, colour in series))
            self.handles[key] = gui.add_uplot(
                tuple(empty for _ in specs), specs, title=title, scales={"x": uplot.Scale(time=False)},
                aspect=2.2)

    def update(self, rows: np.ndarray) -> None:
        """rows: (n, 10) of [t, ref_x, truth_x, est_x, ref_y, truth_y, est_y, error, L_k, nis]."""
        if rows.shape[0] < 2:
            return
        c = rows.T
        self.handles["x"].data = (c[0], c[1], c[2], c[3])
        self.handles["y"].data = (c[0], c[4], c[5], c[6])
        self.handles["error"].data = (c[0], c[7])
        self.handles["weight"].data = (c[0], c[8])
        self.handles["nis"].data = (c[0], c[9])


def rejected(dropped: dict[str, int]) -> int:
    return sum(n for k, n in dropped.items() if k.rsplit("/", 1)[-1] not in NOT_COUNTED_AS_REJECTED)


def services_table(names: Sequence[str], alive: dict[str, bool], health: dict[str, ServiceHealth],
                   fresh: Iterable[str]) -> str:
    """Markdown table of every service: liveliness (zenoh token, else recent health), state,
    counters, and the rejected messages by "topic/reason"."""
    fresh_set = set(fresh)
    lines = ["| service | alive | state | received | published | rejected |", "|---|---|---|---|---|---|"]
    notes = []
    for name in names:
        if name in alive:
            status = "alive" if alive[name] else "gone"
        else:
            status = "alive (health)" if name in fresh_set else "silent"
        h = health.get(name)
        if h is None:
            lines.append(f"| {name} | {status} | | | | |")
            continue
        state = h.state.replace("|", "/")
        lines.append(f"| {name} | {status} | {state} | {h.received} | {h.published} | {rejected(h.dropped)} |")
        if h.dropped:
            top = sorted(h.dropped.items(), key=lambda kv: -kv[1])[:MAX_REASONS]
            notes.append(f"- {name}: " + ", ".join(f"{k} {n}" for k, n in top))
    if notes:
        lines += ["", "dropped by topic/reason:", "", *notes]
    return "\n".join(lines)
