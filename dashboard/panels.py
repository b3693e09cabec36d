"""The dashboard's GUI: controls (left), live plots (right) and the services table.

Widgets are only built and read here, and the tables' text is rendered from the state model
(dashboard/state.py); what a change does is decided there. Labels are stable: tests and people find controls by them
("occlude anchor 2", "Move setpoint", "estimator").
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import viser
from viser import uplot

from uwbquad.common.config import StackConfig
from uwbquad.common.model import N_MEAS
from uwbquad.common.vocabulary import EstimatorKind
from uwbquad.dashboard.state import GateReport, ServiceRow

# Dropdown labels of the estimator kinds.
KIND_LABELS = {str(k): k.label for k in EstimatorKind}
LABEL_KINDS = {v: k for k, v in KIND_LABELS.items()}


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
                               initial_value=KIND_LABELS[cfg.estimator.kind],
                               hint="gated KF: the KF that does not use a fix whose nis exceeds its chi-square "
                                    "gate; 'Gate of the gated KF' on the right shows whether it has fired")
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


# Plots: each is (title, series labels and colours); x is mission time in s.
_PLOTS: dict[str, tuple[str, tuple[tuple[str, str], ...]]] = {
    "x": ("x (m)", (("reference", "#e0a000"), ("truth", "#333340"), ("estimate", "#3c78e6"))),
    "y": ("y (m)", (("reference", "#e0a000"), ("truth", "#333340"), ("estimate", "#3c78e6"))),
    "error": ("estimation error |(x, y) est - truth| (m)", (("error", "#d03030"),)),
    "weight": ("MCC weight L_k", (("L_k", "#2a9a50"),)),
    "nis": ("innovation size (nis)", (("nis", "#9040c0"),)),
}


class Plots:
    """uPlot charts of x, y, estimation error, L_k and nis against mission time (s since the mission start)."""

    def __init__(self, gui: viser.GuiApi) -> None:
        self.handles: dict[str, viser.GuiUplotHandle] = {}
        empty = np.zeros(2)
        for key, (title, series) in _PLOTS.items():
            specs = (uplot.Series(label="mission time (s)"),
                     *(uplot.Series(label=label, stroke=colour, width=1.5) for label, colour in series))
            self.handles[key] = gui.add_uplot(
                tuple(empty for _ in specs), specs, title=title, scales={"x": uplot.Scale(time=False)},
                aspect=2.2)

    def update(self, rows: np.ndarray) -> None:
        """rows: (n, 10) of dashboard.state.PLOT_COLUMNS (t in s of mission time)."""
        if rows.shape[0] < 2:
            return
        c = rows.T
        self.handles["x"].data = (c[0], c[1], c[2], c[3])
        self.handles["y"].data = (c[0], c[4], c[5], c[6])
        self.handles["error"].data = (c[0], c[7])
        self.handles["weight"].data = (c[0], c[8])
        self.handles["nis"].data = (c[0], c[9])


def services_table(rows: Sequence[ServiceRow]) -> str:
    """Markdown table of every service: liveliness (zenoh token, else recent health), state,
    counters, and the rejected messages by "topic/reason"."""
    if not rows:
        return "no service seen yet"
    lines = ["| service | alive | state | received | published | rejected |", "|---|---|---|---|---|---|"]
    notes = []
    for row in rows:
        h = row.health
        if h is None:
            lines.append(f"| {row.name} | {row.status} | | | | |")
            continue
        state = h.state.replace("|", "/")
        lines.append(f"| {row.name} | {row.status} | {state} | {h.received} | {h.published} | {row.rejected} |")
        if row.top_drops:
            notes.append(f"- {row.name}: " + ", ".join(f"{k} {n}" for k, n in row.top_drops))
    if notes:
        lines += ["", "dropped by topic/reason:", "", *notes]
    return "\n".join(lines)


def gate_note(g: GateReport) -> str:
    """Why the gated KF does or does not differ from the KF, from the estimates seen (markdown)."""
    head = (f"The **gated KF** is the KF with a gate: a fix whose nis exceeds **{g.threshold:.2f}** "
            f"(chi-square, {N_MEAS} measurements, p = {g.gate_probability:g}) is not used.")
    if g.steps == 0 or g.largest_nis is None:
        return head + " No KF or gated-KF estimate seen yet (the MCC-KF's nis is another statistic)."
    seen = (f" Seen: {g.steps} KF or gated-KF steps, {g.above} with nis above the gate "
            f"(largest nis {g.largest_nis:.2f}), {g.gated_out} fixes gated out.")
    if g.above == 0:
        return head + seen + (" Every nis so far is below the gate, so the gate has not fired and the gated KF "
                              "has used every fix, as the KF does.")
    return head + seen
