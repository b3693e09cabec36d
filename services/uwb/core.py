"""The virtual UWB system: anchors two-way ranging to the true tag, NLOS (occluded) anchors,
multilateration, and the Pozyx firmware's behaviours (missed fixes published as zeros, the moving
median pre-filter). Pure: no I/O, no clock; randomness from the Generator it is given.

Paired Monte Carlo: every step draws the same random numbers in the same order whatever happens
(occlusion, dropouts, failures, tag position): 2n standard normals, n chi-square(3) variates, n + 1
uniforms for n anchors ("all" schedule, `step`); 2 standard normals, 1 chi-square(3) variate and 2
uniforms per slot ("slot" schedule, `step_slot`). So two flights with one seed see the same noise on
the LOS anchors even when one of them has an anchor occluded, and their trajectories may differ freely.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from uwbquad.common.config import UwbConfig
from uwbquad.common.constraints import NLOS_BIAS, NLOS_DROPOUT, NLOS_SPREAD
from uwbquad.common.errors import ConfigError
from uwbquad.services.uwb.multilateration import Fix, Multilaterator

log = logging.getLogger(__name__)

_ZERO3 = np.zeros(3)
_ZERO3.flags.writeable = False


@dataclass(frozen=True, slots=True)
class UwbOutput:
    """One UWB round at time t.

    anchor_ids, and per anchor: ranges m (0.0 where not valid), valid, nlos (the anchor was occluded:
    emulator ground truth, for display and evaluation). The published fix: fix m ENU, or None when
    nothing is published (a failed fix without zero_on_failure); with the median pre-filter on, the
    median of the last fixes (filtered True). n_used and residual_rms (m) describe this round's own
    multilateration: 0 and 0.0 for a failed fix, also when the median still publishes a position.
    raw_fix is this round's multilateration before the median (None when it failed); reason says why
    a fix failed: "ok", "late" (firmware miss), "residual" (RMS above max_residual), or the
    multilaterator's reason ("too_few_anchors", "degenerate", "not_converged")."""

    t: float
    anchor_ids: tuple[int, ...]
    ranges: np.ndarray
    valid: np.ndarray
    nlos: np.ndarray
    fix: np.ndarray | None
    n_used: int
    residual_rms: float
    filtered: bool
    raw_fix: np.ndarray | None
    reason: str


@dataclass(frozen=True, slots=True)
class AnchorStates:
    """Every anchor's current settings (the content of an AnchorLayout): ids; positions (n, 3) m ENU;
    occluded; nlos_bias m; nlos_spread m; nlos_dropout (extra probability of a missing range);
    heavy_tail (Student-t NLOS excess)."""

    ids: tuple[int, ...]
    positions: np.ndarray
    occluded: np.ndarray
    nlos_bias: np.ndarray
    nlos_spread: np.ndarray
    nlos_dropout: np.ndarray
    heavy_tail: np.ndarray


def _readonly(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


class UwbCore:
    """Ranges, fix and Pozyx behaviours for the anchors of `cfg`; `step` once per UWB round."""

    def __init__(self, cfg: UwbConfig, rng: np.random.Generator) -> None:
        self.cfg = cfg
        self.rng = rng
        self.ids = tuple(a.id for a in cfg.anchors)
        self._index = {aid: i for i, aid in enumerate(self.ids)}
        self.positions = _readonly(np.array([a.position for a in cfg.anchors], dtype=float))
        self._position_list: list[list[float]] = self.positions.tolist()
        n = len(self.ids)
        self.multilaterator = Multilaterator(self.positions, cfg.fix_mode, cfg.known_altitude)
        self._occluded = np.zeros(n, dtype=bool)
        for aid in cfg.occluded:
            self._occluded[self._index[aid]] = True
        self._bias = np.full(n, cfg.nlos_bias)
        self._spread = np.full(n, cfg.nlos_spread)
        self._nlos_dropout = np.full(n, cfg.nlos_dropout)
        self._heavy = np.full(n, cfg.nlos_heavy_tail)
        # Stable sort: events at one instant apply in the order configured.
        self._events = sorted(cfg.occlusion_schedule, key=lambda ev: ev.t)
        self._next_event = 0
        self._window: deque[np.ndarray] = deque(maxlen=max(cfg.median_window, 1))
        self._slot = 0  # slots ranged so far ("slot" schedule): the next anchor is ids[_slot % n]
        self._cycle_ranges = np.zeros(n)
        self._cycle_valid = np.zeros(n, dtype=bool)

    @property
    def n_anchors(self) -> int:
        return len(self.ids)

    def set_anchor(self, anchor_id: int, occluded: bool | None = None, nlos_bias: float | None = None,
                   nlos_spread: float | None = None, nlos_dropout: float | None = None,
                   heavy_tail: bool | None = None) -> None:
        """Change one anchor's NLOS settings (None keeps a setting). nlos_bias m >= 0, nlos_spread m >= 0,
        nlos_dropout a probability. It holds until changed again or until the next scheduled event
        for that anchor. Unknown ids and impossible values raise ConfigError and change nothing."""
        if anchor_id not in self._index:
            raise ConfigError(f"set_anchor: unknown anchor id {anchor_id!r}; anchors are {list(self.ids)}")
        for name, rule, value in (("nlos_bias", NLOS_BIAS, nlos_bias), ("nlos_spread", NLOS_SPREAD, nlos_spread),
                                  ("nlos_dropout", NLOS_DROPOUT, nlos_dropout)):
            if value is not None:
                rule.check(f"set_anchor {anchor_id}: {name}", value)
        i = self._index[anchor_id]
        if occluded is not None:
            self._occluded[i] = bool(occluded)
        if nlos_bias is not None:
            self._bias[i] = nlos_bias
        if nlos_spread is not None:
            self._spread[i] = nlos_spread
        if nlos_dropout is not None:
            self._nlos_dropout[i] = nlos_dropout
        if heavy_tail is not None:
            self._heavy[i] = bool(heavy_tail)
        log.info("anchor %d: occluded=%s bias=%.3g m spread=%.3g m dropout=%.3g heavy_tail=%s", anchor_id,
                 bool(self._occluded[i]), self._bias[i], self._spread[i], self._nlos_dropout[i],
                 bool(self._heavy[i]))

    def anchor_states(self) -> AnchorStates:
        return AnchorStates(self.ids, self.positions, _readonly(self._occluded.copy()),
                            _readonly(self._bias.copy()), _readonly(self._spread.copy()),
                            _readonly(self._nlos_dropout.copy()), _readonly(self._heavy.copy()))

    def _apply_schedule(self, t: float) -> None:
        while self._next_event < len(self._events) and self._events[self._next_event].t <= t:
            ev = self._events[self._next_event]
            self._occluded[self._index[ev.anchor_id]] = ev.occluded
            self._next_event += 1
            log.info("t=%.3f s: anchor %d %s (schedule)", t, ev.anchor_id, "occluded" if ev.occluded else "clear")

    def step(self, t: float, tag_position: np.ndarray) -> UwbOutput:
        """One round at time t (s) with the tag at tag_position (m, ENU)."""
        tag = np.asarray(tag_position, dtype=float)
        if tag.shape != (3,) or not all(map(math.isfinite, tag.tolist())):  # floats: cheaper than np.isfinite
            raise ConfigError(f"tag_position must be 3 finite numbers (m, ENU), got {tag_position!r}")
        self._apply_schedule(t)
        cfg, rng, n = self.cfg, self.rng, len(self.ids)
        # All draws first, in a fixed order and number, whatever is then used.
        normals = rng.standard_normal(2 * n)
        chi2 = rng.chisquare(3.0, n)
        uniforms = rng.random(n + 1)
        occ = self._occluded.copy()
        # Per anchor in plain floats (the float operations of the array form, in its order: for n = 6 the
        # arrays cost more in calls than in arithmetic).
        x, y, zt = tag.tolist()
        gauss, chi, unif = normals.tolist(), chi2.tolist(), uniforms.tolist()
        std, p_los = cfg.range_noise_std, cfg.range_dropout
        ranges_l, valid_l = [], []
        for i, (a, o, spread, heavy, bias, q) in enumerate(zip(
                self._position_list, occ.tolist(), self._spread.tolist(), self._heavy.tolist(), self._bias.tolist(),
                self._nlos_dropout.tolist(), strict=True)):
            dx, dy, dz = x - a[0], y - a[1], zt - a[2]
            measured = math.sqrt(dx * dx + dy * dy + dz * dz) + std * gauss[i]
            if o:  # NLOS excess path >= 0: |N(0, spread)|, or |t_3| * spread with t_3 = Z / sqrt(chi2_3 / 3)
                z = abs(gauss[n + i])
                measured += bias + spread * (z / math.sqrt(chi[i] / 3.0) if heavy else z)
            else:
                measured += 0.0  # as the array form adds its 0.0 (which turns a -0.0 into 0.0)
            # One uniform per anchor decides its dropout: LOS misses with p, NLOS with 1 - (1 - p)(1 - q),
            # so occluding an anchor only adds misses to the ones it already had.
            ok = unif[i] >= (1.0 - (1.0 - p_los) * (1.0 - q) if o else p_los)
            valid_l.append(ok)
            ranges_l.append(max(measured, 0.0) if ok else 0.0)
        ranges, valid = np.array(ranges_l), np.array(valid_l)

        published, n_used, residual, filtered, raw, reason = self._fix(ranges, valid, float(uniforms[n]))
        return UwbOutput(t, self.ids, _readonly(ranges), _readonly(valid), _readonly(occ), published, n_used,
                         residual, filtered, raw, reason)

    def step_slot(self, t: float, tag_position: np.ndarray) -> UwbOutput:
        """One slot of the "slot" schedule at time t (s): the next anchor in turn (ids order) ranges to
        the tag at tag_position (m, ENU). The output holds that one anchor's range; the slot that
        completes a cycle through every anchor also multilaterates the cycle's ranges (each taken at
        its own slot, so a moving tag blurs the fix as on real radios) and publishes the fix as `step`
        does; the other slots publish none (fix None, reason "pending")."""
        tag = np.asarray(tag_position, dtype=float)
        if tag.shape != (3,) or not np.all(np.isfinite(tag)):
            raise ConfigError(f"tag_position must be 3 finite numbers (m, ENU), got {tag_position!r}")
        self._apply_schedule(t)
        cfg, rng, n = self.cfg, self.rng, len(self.ids)
        normals = rng.standard_normal(2)  # fixed draws per slot, as in `step`
        chi2 = float(rng.chisquare(3.0))
        uniforms = rng.random(2)
        i = self._slot % n
        self._slot += 1
        occ = bool(self._occluded[i])
        true = float(np.linalg.norm(tag - self.positions[i]))
        z = abs(float(normals[1]))
        excess = float(self._spread[i]) * (z / np.sqrt(chi2 / 3.0) if self._heavy[i] else z)
        measured = true + cfg.range_noise_std * float(normals[0]) + (float(self._bias[i]) + excess if occ else 0.0)
        p_los = cfg.range_dropout
        p_miss = 1.0 - (1.0 - p_los) * (1.0 - float(self._nlos_dropout[i])) if occ else p_los
        valid = bool(uniforms[0] >= p_miss)
        value = max(measured, 0.0) if valid else 0.0
        self._cycle_ranges[i], self._cycle_valid[i] = value, valid
        one = (self.ids[i],)
        r, v, o = _readonly(np.array([value])), _readonly(np.array([valid])), _readonly(np.array([occ]))
        if i < n - 1:
            return UwbOutput(t, one, r, v, o, None, 0, 0.0, False, None, "pending")
        published, n_used, residual, filtered, raw, reason = self._fix(
            self._cycle_ranges.copy(), self._cycle_valid.copy(), float(uniforms[1]))
        return UwbOutput(t, one, r, v, o, published, n_used, residual, filtered, raw, reason)

    def _fix(self, ranges: np.ndarray, valid: np.ndarray,
             u_fail: float) -> tuple[np.ndarray | None, int, float, bool, np.ndarray | None, str]:
        """Multilaterate, apply the firmware's failures (u_fail: the uniform deciding a late fix),
        zeros on failure and the moving median: (published, n_used, residual_rms, filtered, raw, reason)."""
        return self._firmware(self.multilaterator.solve(ranges, valid), u_fail)

    def _firmware(self, sol: Fix, u_fail: float
                  ) -> tuple[np.ndarray | None, int, float, bool, np.ndarray | None, str]:
        """The firmware's failures, zeros on failure and the moving median applied to the solution
        `sol` (two-way or TDoA): as _fix."""
        cfg = self.cfg
        if not sol.ok:
            reason = sol.reason
        elif sol.residual_rms > cfg.max_residual:
            reason = "residual"
        elif u_fail < cfg.fix_fail_prob:
            reason = "late"
        else:
            reason = "ok"

        raw: np.ndarray | None
        if reason == "ok":
            raw, n_used, residual = sol.position, sol.n_used, sol.residual_rms
        else:
            raw, n_used, residual = None, 0, 0.0
        published = raw if raw is not None else (_ZERO3 if cfg.zero_on_failure else None)
        filtered = False
        if published is not None and cfg.median_window > 0:
            # Pozyx "average median": per-axis median of the last k published fixes, zeros included.
            self._window.append(published)
            published = _readonly(_median(self._window))
            filtered = True
        return published, n_used, residual, filtered, raw, reason


def _median(window: deque[np.ndarray]) -> np.ndarray:
    w = np.sort(np.array(window), axis=0)
    k = len(w)
    return w[k // 2].copy() if k % 2 else 0.5 * (w[k // 2 - 1] + w[k // 2])
