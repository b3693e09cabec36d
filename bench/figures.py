"""Figures of the benchmarks (matplotlib, Agg backend, PNG; pyplot's global state is not used).

`flight_figure`: Figures 4-5 of the paper (x, y and psi against time, KF and MCC-KF), for one
representative seed, with a band over all seeds. `sweep_figure`: the paper metric and the mean MCC
weight L_k against a swept parameter.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from uwbquad.bench.montecarlo import SERIES

COLORS = {"kf": "tab:blue", "mcc_kf": "tab:red"}
LABELS = {"kf": "KF", "mcc_kf": "MCC-KF"}
BAND = (5.0, 95.0)  # percentiles of the band over seeds


def _col(series: np.ndarray, name: str) -> np.ndarray:
    return np.asarray(series[:, SERIES.index(name)], dtype=float)


def _band(runs: Sequence[np.ndarray], name: str, grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pointwise percentiles of column `name` over runs, each interpolated onto `grid` (s)."""
    stack = np.stack([np.interp(grid, _col(r, "t"), _col(r, name), left=np.nan, right=np.nan) for r in runs])
    # nanpercentile works column by column in Python; without a NaN, percentile gives the same values at once.
    percentile = np.nanpercentile if np.isnan(stack).any() else np.percentile
    lo, hi = percentile(stack, BAND, axis=0)
    return lo, hi


def flight_figure(runs: Mapping[str, Sequence[np.ndarray]], representative: int, reference: Sequence[float],
                  title: str, path: Path, occlusion_t: float | None = None, rep_seed: int | None = None) -> None:
    """x (m), y (m) and psi (rad) against t (s). runs[estimator][i] is seed i's SERIES array; the
    line is run `representative`'s estimate (its truth dotted), the band BAND percentiles of the
    estimate over all runs, the dashed black line the reference."""
    fig = Figure(figsize=(8.0, 7.5))
    FigureCanvasAgg(fig)
    axes = fig.subplots(3, 1, sharex=True)
    t_start = max(float(np.nanmin(_col(r, "t"))) for rs in runs.values() for r in rs if len(r))
    t_end = min(float(np.nanmax(_col(r, "t"))) for rs in runs.values() for r in rs if len(r))
    grid = np.linspace(t_start, t_end, 600)
    for ax, (name, ref, unit) in zip(axes, (("x", reference[0], "m"), ("y", reference[1], "m"),
                                            ("psi", reference[2], "rad")), strict=True):
        for est, rs in runs.items():
            if not rs:
                continue
            color = COLORS.get(est)
            lo, hi = _band(rs, f"est_{name}", grid)
            ax.fill_between(grid, lo, hi, color=color, alpha=0.18, linewidth=0,
                            label=f"{LABELS.get(est, est)} {BAND[0]:g}-{BAND[1]:g} % over {len(rs)} seeds")
            rep = rs[representative]
            ax.plot(_col(rep, "t"), _col(rep, f"est_{name}"), color=color, linewidth=1.1,
                    label=f"{LABELS.get(est, est)} estimate")
            ax.plot(_col(rep, "t"), _col(rep, f"true_{name}"), color=color, linewidth=0.8, linestyle=":",
                    label=f"{LABELS.get(est, est)} truth")
        ax.axhline(ref, color="black", linestyle="--", linewidth=0.9, label="reference")
        if occlusion_t is not None and occlusion_t < t_end:
            ax.axvline(occlusion_t, color="gray", linewidth=0.8)
        ax.set_ylabel(f"{name} ({unit})")
        ax.grid(True, alpha=0.3)
    if occlusion_t is not None and occlusion_t < t_end:
        axes[0].annotate("anchor occluded", (occlusion_t, 1.0), xycoords=("data", "axes fraction"),
                         xytext=(3, -12), textcoords="offset points", fontsize=8, color="gray")
    # The position estimate is bounded to a sensible range so a zero-fix shot does not flatten the plot.
    for ax, ref in zip(axes[:2], reference[:2], strict=False):
        lo, hi = ax.get_ylim()
        ax.set_ylim(max(lo, ref - 3.0), min(hi, ref + 3.0))
    axes[-1].set_xlabel("t (s)")
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=4, fontsize=7, frameon=False)
    seed_note = f" (lines: seed {rep_seed})" if rep_seed is not None else ""
    fig.suptitle(title + seed_note, fontsize=10)
    fig.tight_layout(rect=(0.0, 0.05, 1.0, 1.0))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)


def sweep_figure(x: Sequence[float], curves: Mapping[str, tuple[Sequence[float], Sequence[float], Sequence[float]]],
                 baselines: Mapping[str, tuple[float, float, float]], weights: Mapping[str, Sequence[float]] | None,
                 xlabel: str, title: str, path: Path, chosen: float | None = None) -> None:
    """curves[label] = (mean, lo, hi) of the paper metric (m^2) at each x, drawn with error bars;
    baselines[label] = (mean, lo, hi) drawn as a horizontal band; weights[label]: mean L_k at each x,
    on a second panel (omitted when None)."""
    n_panels = 2 if weights else 1
    fig = Figure(figsize=(7.5, 3.4 * n_panels))
    FigureCanvasAgg(fig)
    axes = fig.subplots(n_panels, 1, sharex=True, squeeze=False)
    ax = axes[0, 0]
    xs = np.asarray(x, dtype=float)
    for i, (label, (m, lo, hi)) in enumerate(curves.items()):
        m_, lo_, hi_ = (np.asarray(v, dtype=float) for v in (m, lo, hi))
        color = f"C{i}"
        ax.errorbar(xs, m_, yerr=[m_ - lo_, hi_ - m_], color=color, marker="o", markersize=3, capsize=2,
                    label=label)
    for i, (label, (bm, blo, bhi)) in enumerate(baselines.items()):
        color = f"C{i}"
        ax.axhspan(blo, bhi, color=color, alpha=0.12)
        ax.axhline(bm, color=color, linestyle="--", linewidth=0.9, label=label)
    if chosen is not None:
        for a in axes[:, 0]:
            a.axvline(chosen, color="black", linewidth=0.8, linestyle=":")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_ylabel("MSE est. (x, y) vs ref. (m²)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    if weights:
        wax = axes[1, 0]
        for i, (label, w) in enumerate(weights.items()):
            wax.plot(xs, np.asarray(w, dtype=float), color=f"C{i}", marker="o", markersize=3, label=label)
        wax.axhline(0.99, color="gray", linewidth=0.8, linestyle="--")
        wax.axhline(0.01, color="gray", linewidth=0.8, linestyle="--")
        wax.set_ylim(-0.02, 1.02)
        wax.set_ylabel("mean L_k")
        wax.grid(True, which="both", alpha=0.3)
        wax.legend(fontsize=7)
    axes[-1, 0].set_xlabel(xlabel)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
