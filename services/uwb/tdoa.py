"""The virtual UWB system in TDoA mode (uwb.mode "tdoa"): synchronised anchors transmit in turn and the
tag, listening only, measures differences of its distances to them. Pure: no I/O, no clock; randomness
from the Generator it is given.

Schedule (TDMA, as in the Loco Positioning System's TDoA2): anchor ids[s % n] transmits in slot s,
one slot every uwb.slot_period s (by default 1 / (rate_hz n): every anchor once per UWB period), s the
mission time over slot_period, rounded (so a restarted service keeps the anchors' schedule). A
reception whose slot does not follow the tag's last reception's (slots skipped, t - t_prev >= 2
slot_period: stale truth while a plant restarts) starts afresh: its difference is invalid (it would
span the gap) and the cycle's earlier differences are dropped.

Pairs: consecutive, as in TDoA2: at the reception of slot s the tag publishes the difference between
this anchor (j) and the one of the slot before (i): delta = d_j - d_i (m), d_a = ||p - a_a||. So each
anchor enters two differences per cycle (as j, then as i), and an NLOS anchor corrupts those two and
no other (against a reference anchor, an NLOS reference would corrupt every difference). The slot
that completes a cycle (anchor ids[n-1]) also multilaterates the cycle's n differences
(services/uwb/multilateration.py, TdoaMultilaterator) into the fix the paper's estimators take, with
the two-way fix's firmware behaviours (fix_fail_prob, zeros on failure, the moving median).

Errors, per reception (the time of arrival of a packet, in m of light travel):
    toa_s = d_a(t_s) + c_a + (range_noise_std / sqrt 2) n_s + [occluded] (nlos_bias + excess_s)
and delta_s = toa_s - toa_{s-1} + skew: the noise of a difference has std range_noise_std (the two-way
noise, so the estimator's range_std serves both modes), and consecutive differences share a reception
(their noise correlates at -1/2). The NLOS excess and dropout are those of two-way ranging, per
anchor and per reception (nlos_bias, nlos_spread, nlos_heavy_tail, nlos_dropout, the occlusion
schedule and AnchorCommands: services/uwb/core.py); a missed reception invalidates both differences it
enters. Clock errors: c_a, anchor a's synchronisation error, constant, N(0, tdoa_clock_offset_std^2)
drawn once at start from the anchors' stream, the same for every tag of a fleet (a per-anchor range
bias the estimator's bias states can take up, up to a common offset that no difference sees);
skew = tdoa_clock_skew 1e-6 slot_period c, the tag's clock rate error (ppm) over the interval between
two receptions, less the nominal interval it subtracts (c the speed of light): a constant on every
difference.

Paired Monte Carlo: n standard normals at start (from the tag's stream, used for the offsets only
without an anchors' stream); then per slot, whatever happens, 2 standard normals,
1 chi-square(3) variate and 2 uniforms (as the two-way "slot" schedule).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from uwbquad.common.config import UwbConfig
from uwbquad.common.errors import ConfigError
from uwbquad.services.uwb.core import UwbCore, _readonly
from uwbquad.services.uwb.multilateration import TdoaMultilaterator

SPEED_OF_LIGHT = 299_792_458.0  # m/s


@dataclass(frozen=True, slots=True)
class TdoaOutput:
    """One TDoA slot at time t: the pairs (anchor ids) and differences d_j - d_i m (0.0 where not
    valid), valid, nlos (either anchor occluded: emulator ground truth). The fix fields are those of
    UwbOutput: the slot completing a cycle publishes the cycle's fix (fix None elsewhere, reason
    "pending"); n_used counts the differences that went into it."""

    t: float
    anchor_i: tuple[int, ...]
    anchor_j: tuple[int, ...]
    differences: np.ndarray
    valid: np.ndarray
    nlos: np.ndarray
    fix: np.ndarray | None
    n_used: int
    residual_rms: float
    filtered: bool
    raw_fix: np.ndarray | None
    reason: str


class TdoaCore(UwbCore):
    """The anchors of `cfg` in TDoA mode (module docstring); `step_tdoa` once per slot. Anchor settings,
    the occlusion schedule and the fix's firmware behaviours are UwbCore's."""

    def __init__(self, cfg: UwbConfig, rng: np.random.Generator,
                 anchor_rng: np.random.Generator | None = None) -> None:
        super().__init__(cfg, rng)
        n = len(self.ids)
        self.tdoa_multilaterator = TdoaMultilaterator(self.positions, cfg.fix_mode, cfg.known_altitude)
        # The clock errors belong to the anchors: from anchor_rng, the stream every tag of a fleet
        # shares (services/graph.py "uwb_anchors"). The tag's n normals are drawn all the same, so
        # its noise stream does not depend on where the offsets come from.
        own = rng.standard_normal(n)
        offsets = own if anchor_rng is None else anchor_rng.standard_normal(n)
        self.clock_offsets = _readonly(cfg.tdoa_clock_offset_std * offsets)
        self._slot_period = cfg.slot_period
        self._skew = cfg.tdoa_clock_skew * 1e-6 * cfg.slot_period * SPEED_OF_LIGHT
        # The last reception: (mission slot index, toa m, received, occluded).
        self._prev: tuple[int, float, bool, bool] | None = None
        self._cycle_diff = np.zeros(n)
        self._cycle_valid = np.zeros(n, dtype=bool)
        self._pair_i = np.array([(k - 1) % n for k in range(n)])  # slot k's difference: anchor k-1 to k
        self._pair_j = np.arange(n)

    def step_tdoa(self, t: float, tag_position: np.ndarray) -> TdoaOutput:
        """One slot at time t (s): the next anchor in turn transmits, the tag at tag_position (m, ENU)
        receives it and measures the difference to the previous slot's anchor."""
        tag = np.asarray(tag_position, dtype=float)
        if tag.shape != (3,) or not np.all(np.isfinite(tag)):
            raise ConfigError(f"tag_position must be 3 finite numbers (m, ENU), got {tag_position!r}")
        self._apply_schedule(t)
        cfg, rng, n = self.cfg, self.rng, len(self.ids)
        normals = rng.standard_normal(2)  # fixed draws per slot
        chi2 = float(rng.chisquare(3.0))
        uniforms = rng.random(2)
        # The mission's slot index picks the anchor, so a restarted service keeps the schedule.
        slot = round(t / self._slot_period)
        k = slot % n
        occ = bool(self._occluded[k])
        true = float(np.linalg.norm(tag - self.positions[k]))
        z = abs(float(normals[1]))
        excess = float(self._spread[k]) * (z / math.sqrt(chi2 / 3.0) if self._heavy[k] else z)
        toa = (true + float(self.clock_offsets[k]) + cfg.range_noise_std / math.sqrt(2.0) * float(normals[0])
               + (float(self._bias[k]) + excess if occ else 0.0))
        p_los = cfg.range_dropout
        p_miss = 1.0 - (1.0 - p_los) * (1.0 - float(self._nlos_dropout[k])) if occ else p_los
        received = bool(uniforms[0] >= p_miss)
        prev, self._prev = self._prev, (slot, toa, received, occ)
        i = (k - 1) % n
        if prev is not None and prev[0] != slot - 1:
            # Slots were skipped (stale truth): the last reception is not the previous slot's, and
            # the cycle's differences before the gap are not this cycle's.
            prev = None
            self._cycle_valid[:] = False
        valid = prev is not None and received and prev[2]
        value = toa - prev[1] + self._skew if valid and prev is not None else 0.0
        nlos = occ or (prev is not None and prev[3])
        self._cycle_diff[k], self._cycle_valid[k] = value, valid
        ai, aj = (self.ids[i],), (self.ids[k],)
        d, v, o = _readonly(np.array([value])), _readonly(np.array([valid])), _readonly(np.array([nlos]))
        if k < n - 1:
            return TdoaOutput(t, ai, aj, d, v, o, None, 0, 0.0, False, None, "pending")
        sol = self.tdoa_multilaterator.solve(self._pair_i, self._pair_j, self._cycle_diff.copy(),
                                             self._cycle_valid.copy())
        published, n_used, residual, filtered, raw, reason = self._firmware(sol, float(uniforms[1]))
        return TdoaOutput(t, ai, aj, d, v, o, published, n_used, residual, filtered, raw, reason)
