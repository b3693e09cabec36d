"""Multilateration of a UWB tag from two-way ranges to fixed anchors (positions m, ENU), and from time
differences of arrival (`TdoaMultilaterator`, at the end: uwb.mode "tdoa").

Least squares on the range residuals rho_i - ||p - a_i||: Gauss-Newton iterations that use the full
Hessian (Newton) whenever it is positive definite, warm-started from the previous fix, with a
closed-form linearised least-squares start when there is none or the warm start fails.
"3d" solves (x, y, z); "2.5d" holds z at a known altitude and solves (x, y), which is what a flat
anchor layout (all anchors at one height) allows.

The iterations run on Python floats, not numpy arrays: with a handful of anchors each numpy call
costs more in overhead than its arithmetic, and scalar code measured about twice as fast per iteration
for 6 anchors (about 7 us against 16 us on the same loaded 2-core machine); a warm-started solve for
6 anchors takes 10 to 60 us (bench/perf.py measures it). Validation and geometry checks use numpy.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from uwbquad.common.errors import ConfigError, GeometryError

MODES = ("3d", "2.5d")
MIN_ANCHORS = {"3d": 4, "2.5d": 3}

# det(H) / (trace(H)/dim)^dim below this means the valid anchors give no fix: roughly a DOP > ~500.
_DEGENERATE_RATIO = 1e-6
_NAN3 = np.full(3, np.nan)
_NAN3.flags.writeable = False


class Fix(NamedTuple):
    """One multilateration result (a NamedTuple: immutable and cheap to build at every solve).

    position m ENU (NaN when not ok); residual_rms m, RMS of the range residuals over the anchors used;
    n_used anchors went into it; reason "ok", "too_few_anchors", "degenerate" or "not_converged";
    iterations in the accepted run."""

    position: np.ndarray
    residual_rms: float
    n_used: int
    ok: bool
    reason: str
    iterations: int = 0


def _failed(reason: str, n_used: int) -> Fix:
    return Fix(_NAN3, math.nan, n_used, False, reason)


def _check_solver_settings(mode: str, known_altitude: float, max_iter: int, **positive: float) -> None:
    """The multilaterators' settings: a known mode, a finite altitude, max_iter >= 1, and each of
    `positive` a positive finite number (ConfigError naming the setting)."""
    if mode not in MODES:
        raise ConfigError(f"mode must be one of {MODES}, got {mode!r}")
    if not math.isfinite(known_altitude):
        raise ConfigError(f"known_altitude must be finite, got {known_altitude!r}")
    if max_iter < 1:
        raise ConfigError(f"max_iter must be >= 1, got {max_iter}")
    for name, v in positive.items():
        if not (math.isfinite(v) and v > 0):
            raise ConfigError(f"{name} must be a positive finite number, got {v!r}")


def _check_anchors(anchor_positions: object) -> np.ndarray:
    try:
        a = np.array(anchor_positions, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"anchor_positions must be an (n, 3) array of numbers: {exc}") from None
    if a.ndim != 2 or a.shape[1] != 3:
        raise ConfigError(f"anchor_positions must have shape (n, 3), got {a.shape}")
    if not np.all(np.isfinite(a)):
        bad = sorted({int(i) for i in np.nonzero(~np.isfinite(a))[0]})
        raise ConfigError(f"anchor_positions rows {bad} are not finite")
    return a


def _flatness(points: np.ndarray) -> tuple[float, float]:
    """(smallest, largest) singular value of the centred points / sqrt(n): RMS spread (m) across the
    thinnest and along the widest direction."""
    s = np.linalg.svd(points - points.mean(axis=0), compute_uv=False) / math.sqrt(len(points))
    return float(s[-1]), float(s[0])


def check_geometry(anchor_positions: np.ndarray, mode: str, planarity_tol: float = 0.01) -> None:
    """Raise GeometryError if the anchors cannot give a `mode` fix anywhere: too few, duplicated,
    coplanar (3d) or collinear in the horizontal plane (2.5d). "Coplanar" means the RMS distance from
    the best-fitting plane is below planarity_tol times the RMS spread along the widest direction."""
    a = anchor_positions
    need = MIN_ANCHORS[mode]
    if len(a) < need:
        raise GeometryError(f"a {mode} fix needs at least {need} anchors, got {len(a)}")
    d = np.linalg.norm(a[:, None, :] - a[None, :, :], axis=2)
    i, j = np.nonzero(np.triu(d < 1e-6, k=1))
    if len(i):
        raise GeometryError(f"anchors {int(i[0])} and {int(j[0])} have the same position {a[i[0]].tolist()}")
    if mode == "3d":
        thin, wide = _flatness(a)
        if thin < planarity_tol * wide:
            raise GeometryError(
                f"anchors are coplanar for a 3d fix: RMS {thin:.4g} m off their best-fitting plane against "
                f"a spread of {wide:.4g} m (tolerance {planarity_tol:g}); use mode '2.5d' with a known "
                "altitude, or place anchors at different heights")
    else:
        thin, wide = _flatness(a[:, :2])
        if thin < planarity_tol * wide:
            raise GeometryError(
                f"anchors are collinear in the horizontal plane for a 2.5d fix: RMS {thin:.4g} m off their "
                f"best-fitting line against a spread of {wide:.4g} m (tolerance {planarity_tol:g})")


def position_dop(anchor_positions: np.ndarray, point: np.ndarray, mode: str = "3d") -> float:
    """Position dilution of precision at `point` (m, ENU): sqrt(trace((H^T H)^-1)) with H the unit
    line-of-sight vectors to the anchors. For "2.5d" (z known) H keeps the horizontal components, so
    this is the horizontal DOP. The position error RMS is about sigma_range * DOP for small noise.
    Returns inf where the geometry gives no fix."""
    if mode not in MODES:
        raise ConfigError(f"mode must be one of {MODES}, got {mode!r}")
    a = _check_anchors(anchor_positions)
    diff = np.asarray(point, dtype=float).reshape(3) - a
    H = diff / np.linalg.norm(diff, axis=1)[:, None]
    if mode == "2.5d":
        H = H[:, :2]
    try:
        cov = np.linalg.inv(H.T @ H)
    except np.linalg.LinAlgError:
        return math.inf
    tr = float(np.trace(cov))
    return math.sqrt(tr) if tr > 0 and math.isfinite(tr) else math.inf


def _solve2(h00: float, h01: float, h11: float, g0: float, g1: float, positive_definite: bool = False
            ) -> tuple[float, float] | None:
    """H dp = g for symmetric 2x2 H; None when H is (nearly) singular, or, with positive_definite,
    not positive definite."""
    det = h00 * h11 - h01 * h01
    tr = h00 + h11
    if positive_definite and not h00 > 0.0:
        return None
    if not (tr > 0.0 and det > _DEGENERATE_RATIO * (0.5 * tr) ** 2):  # also False for NaN
        return None
    return (h11 * g0 - h01 * g1) / det, (h00 * g1 - h01 * g0) / det


def _solve3(h00: float, h01: float, h02: float, h11: float, h12: float, h22: float,
            g0: float, g1: float, g2: float, positive_definite: bool = False
            ) -> tuple[float, float, float] | None:
    """H dp = g for symmetric 3x3 H by its adjugate; None when H is (nearly) singular, or, with
    positive_definite, not positive definite (Sylvester: leading minors h00, c22, det all > 0)."""
    c22 = h00 * h11 - h01 * h01
    if positive_definite and not (h00 > 0.0 and c22 > 0.0):
        return None
    c00 = h11 * h22 - h12 * h12
    c01 = h02 * h12 - h01 * h22
    c02 = h01 * h12 - h02 * h11
    det = h00 * c00 + h01 * c01 + h02 * c02
    tr = h00 + h11 + h22
    if not (tr > 0.0 and det > _DEGENERATE_RATIO * (tr / 3.0) ** 3):
        return None
    c11 = h00 * h22 - h02 * h02
    c12 = h01 * h02 - h00 * h12
    return ((c00 * g0 + c01 * g1 + c02 * g2) / det, (c01 * g0 + c11 * g1 + c12 * g2) / det,
            (c02 * g0 + c12 * g1 + c22 * g2) / det)


def _converged(step: float, prev: float, tol: float) -> bool:
    """A step below tol, or a remaining error predicted below tol: with linear convergence at rate
    c = step / prev the steps still to come sum to step * c / (1 - c) (Aitken). Newton steps converge
    quadratically, c falls at each step, and the prediction is conservative once the steps are small."""
    if step <= tol:
        return True
    if prev == math.inf:
        return False
    c = step / prev
    return c < 0.5 and step * c < tol * (1.0 - c)


class Multilaterator:
    """Least-squares tag position from two-way ranges to `anchor_positions` ((n, 3), m, ENU).

    mode "3d" needs >= 4 valid ranges and non-coplanar anchors; "2.5d" holds z = known_altitude (m)
    and needs >= 3 valid ranges and anchors not collinear in xy. Layout problems raise GeometryError
    (ConfigError for malformed input) here; a solve that cannot give a fix returns ok False.

    max_iter caps the iterations; they stop when the remaining error, predicted from the last two steps,
    is below tol (m) or below rtol times the residual RMS. A warm-started solution whose residual RMS
    exceeds retry_residual (m) is solved again from the closed-form start and the better of the two
    kept (guards against a local minimum after a jump of the tag).
    """

    def __init__(self, anchor_positions: np.ndarray, mode: str = "3d", known_altitude: float = 1.0, *,
                 max_iter: int = 12, tol: float = 1e-9, rtol: float = 1e-3, retry_residual: float = 0.5,
                 planarity_tol: float = 0.01) -> None:
        _check_solver_settings(mode, known_altitude, max_iter, tol=tol, rtol=rtol, retry_residual=retry_residual,
                               planarity_tol=planarity_tol)
        a = _check_anchors(anchor_positions)
        check_geometry(a, mode, planarity_tol)
        a.flags.writeable = False
        self.anchors = a
        self.mode = mode
        self.known_altitude = float(known_altitude)
        self.min_anchors = MIN_ANCHORS[mode]
        self.max_iter = int(max_iter)
        self.tol = float(tol)
        self.rtol = float(rtol)
        self.retry_residual = float(retry_residual)
        self._last: tuple[float, float, float] | None = None
        z = self.known_altitude
        # Per anchor, as Python floats: 3d (x, y, z, h); 2.5d (x, y, (z_tag - z)^2, h), the vertical
        # term being constant; h = |a|^2 / 2 (2.5d: minus z z_tag) enters the closed-form start.
        if mode == "3d":
            self._rows = [(x, y, w, 0.5 * (x * x + y * y + w * w)) for x, y, w in a.tolist()]
        else:
            self._rows = [(x, y, (z - w) ** 2, 0.5 * (x * x + y * y + w * w) - w * z)
                          for x, y, w in a.tolist()]

    @property
    def n_anchors(self) -> int:
        return len(self.anchors)

    @property
    def last_position(self) -> np.ndarray | None:
        """The last ok fix (m, ENU), the warm start of the next solve."""
        return None if self._last is None else np.array(self._last)

    def reset(self) -> None:
        """Forget the warm start."""
        self._last = None

    def solve(self, ranges: np.ndarray, valid: np.ndarray, guess: np.ndarray | None = None) -> Fix:
        """Fix from `ranges` (m, one per anchor) where `valid`; a NaN, inf or negative range counts as
        not valid. `guess` (m, ENU) overrides the warm start (the previous ok fix)."""
        n = len(self._rows)
        r = np.asarray(ranges, dtype=float)
        v = np.asarray(valid, dtype=bool)
        if r.shape != (n,) or v.shape != (n,):
            raise ConfigError(f"ranges and valid must have shape ({n},), got {r.shape} and {v.shape}")
        rl, vl = r.tolist(), v.tolist()
        if all(vl) and sum(rl) < math.inf and min(rl) >= 0.0:  # the usual case; a NaN fails the sum test
            sel = list(zip(self._rows, rl, strict=True))
        else:  # NaN fails both comparisons, inf the second
            sel = [(row, x) for row, x, ok in zip(self._rows, rl, vl, strict=True) if ok and 0.0 <= x < math.inf]
        m = len(sel)
        if m < self.min_anchors:
            return _failed("too_few_anchors", m)
        start: tuple[float, float, float] | None
        if guess is None:
            start = self._last
        else:
            g = np.asarray(guess, dtype=float).reshape(3)
            if not np.all(np.isfinite(g)):
                raise ConfigError(f"guess must be finite, got {g.tolist()}")
            start = (float(g[0]), float(g[1]), float(g[2]))
        iterate = self._iterate3 if self.mode == "3d" else self._iterate2
        first: Fix | None = None
        if start is not None:
            first = iterate(sel, start)
            if first.ok and first.residual_rms <= self.retry_residual:
                self._last = _start_of(first)
                return first
        init = self._linear_start(sel)
        if init is None:
            best = first if first is not None and first.ok else _failed("degenerate", m)
        else:
            second = iterate(sel, init)
            if first is not None and first.ok and (not second.ok or first.residual_rms <= second.residual_rms):
                best = first
            else:
                best = second
        if best.ok:
            self._last = _start_of(best)
        return best

    def _linear_start(self, sel: list[tuple[tuple[float, float, float, float], float]]
                      ) -> tuple[float, float, float] | None:
        """Closed-form start: subtracting the mean of rho_i^2 = |p|^2 - 2 a_i.p + |a_i|^2 over the
        anchors removes |p|^2 and leaves (a_i - a_mean).p = b_i - b_mean, b_i = |a_i|^2 / 2 - rho_i^2 / 2,
        solved in least squares (2.5d: the known z term is in b, and only x, y are unknown)."""
        m = len(sel)
        rows3 = self.mode == "3d"
        mx = my = mz = mb = 0.0
        for (ax, ay, az, h), r in sel:  # in 2.5d az is the vertical term, unused here
            mx += ax
            my += ay
            mz += az
            mb += h - 0.5 * r * r
        mx /= m
        my /= m
        mz /= m
        mb /= m
        s00 = s01 = s02 = s11 = s12 = s22 = t0 = t1 = t2 = 0.0
        for (ax, ay, az, h), r in sel:
            x = ax - mx
            y = ay - my
            b = h - 0.5 * r * r - mb
            s00 += x * x
            s01 += x * y
            s11 += y * y
            t0 += x * b
            t1 += y * b
            if rows3:
                w = az - mz
                s02 += x * w
                s12 += y * w
                s22 += w * w
                t2 += w * b
        if rows3:
            return _solve3(s00, s01, s02, s11, s12, s22, t0, t1, t2)
        p2 = _solve2(s00, s01, s11, t0, t1)
        return None if p2 is None else (p2[0], p2[1], self.known_altitude)

    def _iterate3(self, sel: list[tuple[tuple[float, float, float, float], float]],
                  start: tuple[float, float, float]) -> Fix:
        """Iterations on r_i = rho_i - ||p - a_i||, J_i = u_i^T = (p - a_i)^T / ||p - a_i||:
        p += H^-1 J^T r with the full Hessian of r^T r / 2, H = J^T J - sum_i (r_i / d_i) (I - u_i u_i^T),
        when it is positive definite, else with the Gauss-Newton H = J^T J.
        Plain Gauss-Newton converges only linearly, at a rate of about |r| / (d lambda_min(J^T J)):
        with the default room's weak vertical geometry and an anchor lost, 0.6 to 0.8 per iteration
        (measured), which would need tens of iterations; the full Hessian converges quadratically."""
        m = len(sel)
        tol, rtol2 = self.tol, self.rtol * self.rtol / m
        x, y, z = start
        prev = math.inf
        for it in range(1, self.max_iter + 1):
            h00 = h01 = h02 = h11 = h12 = h22 = g0 = g1 = g2 = ss = 0.0
            s00 = s01 = s02 = s11 = s12 = s22 = sw = 0.0
            for (ax, ay, az, _), rho in sel:
                dx = x - ax
                dy = y - ay
                dz = z - az
                d = math.sqrt(dx * dx + dy * dy + dz * dz)
                if d == 0.0:  # on an anchor: no direction; let the closed-form start take over
                    return _failed("degenerate", m)
                dx /= d
                dy /= d
                dz /= d
                e = rho - d
                w = e / d
                h00 += dx * dx
                h01 += dx * dy
                h02 += dx * dz
                h11 += dy * dy
                h12 += dy * dz
                h22 += dz * dz
                g0 += dx * e
                g1 += dy * e
                g2 += dz * e
                ss += e * e
                wx = w * dx
                wy = w * dy
                wz = w * dz
                s00 += wx * dx
                s01 += wx * dy
                s02 += wx * dz
                s11 += wy * dy
                s12 += wy * dz
                s22 += wz * dz
                sw += w
            dp = _solve3(h00 - sw + s00, h01 + s01, h02 + s02, h11 - sw + s11, h12 + s12, h22 - sw + s22,
                         g0, g1, g2, positive_definite=True)
            if dp is None:
                dp = _solve3(h00, h01, h02, h11, h12, h22, g0, g1, g2)
                if dp is None:
                    return _failed("degenerate", m)
            x += dp[0]
            y += dp[1]
            z += dp[2]
            step = math.sqrt(dp[0] * dp[0] + dp[1] * dp[1] + dp[2] * dp[2])
            if not step < 1e6:  # diverging (or NaN)
                return _failed("not_converged", m)
            # Stop when the optimiser's error is below tol or negligible against the noise: rtol of
            # the residual RMS, of the order of the fix's statistical error. Noiseless ranges
            # (residual ~0) fall back to the absolute tol, so an exact fix stays exact.
            if _converged(step, prev, max(tol, math.sqrt(rtol2 * ss))):
                ss = 0.0
                for (ax, ay, az, _), rho in sel:
                    e = rho - math.sqrt((x - ax) ** 2 + (y - ay) ** 2 + (z - az) ** 2)
                    ss += e * e
                return _ok(x, y, z, math.sqrt(ss / m), m, it)
            prev = step
        return _failed("not_converged", m)

    def _iterate2(self, sel: list[tuple[tuple[float, float, float, float], float]],
                  start: tuple[float, float, float]) -> Fix:
        """As _iterate3 over (x, y) with z = known_altitude: d_i = sqrt(dx^2 + dy^2 + (z - a_iz)^2), u_i the
        horizontal part of the line of sight, and the full Hessian J^T J - sum_i (r_i / d_i) (I - u_i u_i^T)
        (the Hessian of d_i over x, y is (I - u_i u_i^T) / d_i here too)."""
        m = len(sel)
        tol, rtol2 = self.tol, self.rtol * self.rtol / m
        x, y = start[0], start[1]
        prev = math.inf
        for it in range(1, self.max_iter + 1):
            h00 = h01 = h11 = g0 = g1 = ss = s00 = s01 = s11 = sw = 0.0
            for (ax, ay, dz2, _), rho in sel:
                dx = x - ax
                dy = y - ay
                d = math.sqrt(dx * dx + dy * dy + dz2)
                if d == 0.0:
                    return _failed("degenerate", m)
                dx /= d
                dy /= d
                e = rho - d
                w = e / d
                h00 += dx * dx
                h01 += dx * dy
                h11 += dy * dy
                g0 += dx * e
                g1 += dy * e
                ss += e * e
                wx = w * dx
                s00 += wx * dx
                s01 += wx * dy
                s11 += w * dy * dy
                sw += w
            dp = _solve2(h00 - sw + s00, h01 + s01, h11 - sw + s11, g0, g1, positive_definite=True)
            if dp is None:
                dp = _solve2(h00, h01, h11, g0, g1)
                if dp is None:
                    return _failed("degenerate", m)
            x += dp[0]
            y += dp[1]
            step = math.sqrt(dp[0] * dp[0] + dp[1] * dp[1])
            if not step < 1e6:
                return _failed("not_converged", m)
            if _converged(step, prev, max(tol, math.sqrt(rtol2 * ss))):
                ss = 0.0
                for (ax, ay, dz2, _), rho in sel:
                    e = rho - math.sqrt((x - ax) ** 2 + (y - ay) ** 2 + dz2)
                    ss += e * e
                return _ok(x, y, self.known_altitude, math.sqrt(ss / m), m, it)
            prev = step
        return _failed("not_converged", m)


def _ok(x: float, y: float, z: float, residual_rms: float, n_used: int, iterations: int) -> Fix:
    p = np.array((x, y, z))
    p.flags.writeable = False
    return Fix(p, residual_rms, n_used, True, "ok", iterations)


def _start_of(fix: Fix) -> tuple[float, float, float]:
    """A fix's position as the Python floats the iterations start from."""
    x, y, z = fix.position.tolist()
    return (x, y, z)


# A TDoA fix has one unknown fewer per measurement than a two-way one (the time of transmission
# cancels in d_j - d_i): it needs one anchor more than a two-way fix in the same mode.
MIN_DIFFERENCES = {"3d": 4, "2.5d": 3}


class TdoaMultilaterator:
    """Least-squares tag position from time differences of arrival to fixed anchors ((n, 3), m, ENU).

    Measurement k is delta_k = d_j - d_i (m), d_a = ||p - a_a||, for the anchor pair (i_k, j_k) (indices
    into the anchors). Solved on the residuals r_k = delta_k - (d_j - d_i) by Gauss-Newton with
    Levenberg-Marquardt damping, Jacobian rows g_k = u_j - u_i (u_a = (p - a_a) / d_a, the unit line of
    sight). Started from the previous fix (warm start) and, when there is none, it fails, or its residual
    RMS exceeds retry_residual, from the centroid of the anchors used (2.5d: at the known altitude); the
    better of the two is kept. There is no closed-form start for arbitrary pairs.

    The failure semantics are those of the two-way Multilaterator: reason "too_few_anchors" (fewer than
    MIN_DIFFERENCES valid differences, or fewer than MIN_ANCHORS + 1 distinct anchors among them),
    "degenerate" (the normal matrix G^T G singular at the solution, the DOP test of the two-way fix) or
    "not_converged"; layout problems raise GeometryError at construction. "3d" solves (x, y, z); "2.5d"
    holds z = known_altitude and solves (x, y).
    """

    def __init__(self, anchor_positions: np.ndarray, mode: str = "3d", known_altitude: float = 1.0, *,
                 max_iter: int = 40, tol: float = 1e-9, retry_residual: float = 0.5,
                 planarity_tol: float = 0.01) -> None:
        _check_solver_settings(mode, known_altitude, max_iter, tol=tol, retry_residual=retry_residual,
                               planarity_tol=planarity_tol)
        a = _check_anchors(anchor_positions)
        check_geometry(a, mode, planarity_tol)
        if len(a) < MIN_ANCHORS[mode] + 1:
            raise GeometryError(f"a {mode} TDoA fix needs at least {MIN_ANCHORS[mode] + 1} anchors, got {len(a)}")
        a.flags.writeable = False
        self.anchors = a
        self.mode = mode
        self.known_altitude = float(known_altitude)
        self.dim = 3 if mode == "3d" else 2
        self.max_iter = int(max_iter)
        self.tol = float(tol)
        self.retry_residual = float(retry_residual)
        self._last: np.ndarray | None = None

    @property
    def n_anchors(self) -> int:
        return len(self.anchors)

    def reset(self) -> None:
        """Forget the warm start."""
        self._last = None

    def solve(self, anchor_i: object, anchor_j: object, differences: object, valid: object,
              guess: np.ndarray | None = None) -> Fix:
        """Fix from `differences` (m) d_j - d_i for the pairs (anchor_i[k], anchor_j[k]) (indices into the
        anchors) where `valid`; a NaN or inf difference counts as not valid. `guess` (m, ENU) overrides
        the warm start (the previous ok fix)."""
        ii = np.asarray(anchor_i, dtype=int)
        jj = np.asarray(anchor_j, dtype=int)
        z = np.asarray(differences, dtype=float)
        v = np.asarray(valid, dtype=bool)
        m = len(z)
        if not (ii.shape == jj.shape == v.shape == z.shape == (m,)):
            raise ConfigError(f"anchor_i, anchor_j, differences and valid must have one shape (m,), got "
                              f"{ii.shape}, {jj.shape}, {z.shape} and {v.shape}")
        n = len(self.anchors)
        if m and (min(ii.min(), jj.min()) < 0 or max(ii.max(), jj.max()) >= n or np.any(ii == jj)):
            raise ConfigError(f"anchor pairs must be two different indices in 0..{n - 1}, got "
                              f"{list(zip(ii.tolist(), jj.tolist(), strict=True))}")
        use = v & np.isfinite(z)
        ii, jj, z = ii[use], jj[use], z[use]
        used = len(z)
        distinct = len(set(ii.tolist()) | set(jj.tolist()))
        if used < MIN_DIFFERENCES[self.mode] or distinct < MIN_ANCHORS[self.mode] + 1:
            return _failed("too_few_anchors", used)
        if guess is not None:
            g = np.asarray(guess, dtype=float).reshape(3)
            if not np.all(np.isfinite(g)):
                raise ConfigError(f"guess must be finite, got {g.tolist()}")
            start: np.ndarray | None = g[:self.dim].copy()
        else:
            start = None if self._last is None else self._last[:self.dim].copy()
        first: Fix | None = None
        if start is not None:
            first = self._iterate(ii, jj, z, start)
            if first.ok and first.residual_rms <= self.retry_residual:
                self._last = first.position
                return first
        ids = np.union1d(ii, jj)
        starts = [self.anchors[ids].mean(axis=0)[:self.dim]]
        linear = self._linear_start(ii, jj, z)
        if linear is not None:
            starts.insert(0, linear)
        best = first if first is not None else _failed("degenerate", used)
        for s in starts:
            other = self._iterate(ii, jj, z, s)
            if other.ok and (not best.ok or other.residual_rms < best.residual_rms):
                best = other
        if best.ok:
            self._last = best.position
        return best

    def _linear_start(self, ii: np.ndarray, jj: np.ndarray, z: np.ndarray) -> np.ndarray | None:
        """Closed-form start: the pairs chain each anchor's distance to a reference anchor r's,
        d_a = d_r + D_a (D_a summed along the pairs from r), and d_a^2 - d_r^2 = |a|^2 - |a_r|^2
        - 2 (a - a_r).p is then linear in (p, d_r): 2 (a - a_r).p + 2 D_a d_r = |a|^2 - |a_r|^2 - D_a^2
        (2.5d: the known z moves to the right). None when too few anchors are chained to r."""
        links: dict[int, list[tuple[int, float]]] = {}
        for i, j, dz in zip(ii.tolist(), jj.tolist(), z.tolist(), strict=True):
            links.setdefault(i, []).append((j, dz))   # d_j = d_i + dz
            links.setdefault(j, []).append((i, -dz))
        ref = max(links, key=lambda a: len(links[a]))
        offset = {ref: 0.0}
        queue = [ref]
        while queue:
            a = queue.pop()
            for nb, dz in links[a]:
                if nb not in offset:
                    offset[nb] = offset[a] + dz
                    queue.append(nb)
        others = [a for a in offset if a != ref]
        if len(others) < self.dim + 1:
            return None
        ar = self.anchors[ref]
        A = np.empty((len(others), self.dim + 1))
        b = np.empty(len(others))
        for row, a in enumerate(others):
            pa, D = self.anchors[a], offset[a]
            rhs = float(pa @ pa - ar @ ar) - D * D
            if self.dim == 2:
                rhs -= 2.0 * (pa[2] - ar[2]) * self.known_altitude
            A[row, :self.dim] = 2.0 * (pa - ar)[:self.dim]
            A[row, self.dim] = 2.0 * D
            b[row] = rhs
        sol, _, rank, _ = np.linalg.lstsq(A, b, rcond=None)
        if rank < self.dim + 1 or not np.all(np.isfinite(sol)):
            return None
        return np.asarray(sol[:self.dim])

    def _model(self, p: np.ndarray, ii: np.ndarray, jj: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """(d_j - d_i (m,), G (m, dim) with rows u_j - u_i) at p (dim,); None on an anchor."""
        q = p if self.dim == 3 else np.array([p[0], p[1], self.known_altitude])
        diff = q - self.anchors
        d = np.sqrt((diff * diff).sum(axis=1))
        if np.any(d[np.union1d(ii, jj)] == 0.0):
            return None
        u = diff[:, :self.dim] / d[:, None]
        return d[jj] - d[ii], u[jj] - u[ii]

    def _iterate(self, ii: np.ndarray, jj: np.ndarray, z: np.ndarray, start: np.ndarray) -> Fix:
        m, dim = len(z), self.dim
        p = np.array(start, dtype=float)
        model = self._model(p, ii, jj)
        if model is None:
            return _failed("degenerate", m)
        h, G = model
        r = z - h
        cost = float(r @ r)
        lam = 1e-3
        for it in range(1, self.max_iter + 1):
            A = G.T @ G
            tr = float(np.trace(A))
            det = float(np.linalg.det(A))
            if not (tr > 0.0 and det > _DEGENERATE_RATIO * (tr / dim) ** dim):
                return _failed("degenerate", m)
            b = G.T @ r
            while True:  # Levenberg-Marquardt: damp until the step lowers the cost
                dp = np.linalg.solve(A + lam * np.diag(np.diag(A)), b)
                trial = p + dp
                model = self._model(trial, ii, jj)
                if model is not None:
                    h_t, G_t = model
                    r_t = z - h_t
                    cost_t = float(r_t @ r_t)
                    if cost_t <= cost:
                        break
                lam *= 10.0
                if lam > 1e12:  # no step lowers the cost: p is the minimum to the precision of doubles
                    return self._done(p, r, G, m, it)
            p, h, G, r, cost = trial, h_t, G_t, r_t, cost_t
            lam = max(lam / 10.0, 1e-12)
            step = float(np.linalg.norm(dp))
            if not step < 1e6:
                return _failed("not_converged", m)
            if step <= self.tol or step <= 1e-6 * math.sqrt(cost / m):
                return self._done(p, r, G, m, it)
        return _failed("not_converged", m)

    def _done(self, p: np.ndarray, r: np.ndarray, G: np.ndarray, m: int, it: int) -> Fix:
        A = G.T @ G
        tr, det = float(np.trace(A)), float(np.linalg.det(A))
        if not (tr > 0.0 and det > _DEGENERATE_RATIO * (tr / self.dim) ** self.dim):
            return _failed("degenerate", m)
        z = float(p[2]) if self.dim == 3 else self.known_altitude
        return _ok(float(p[0]), float(p[1]), z, math.sqrt(float(r @ r) / m), m, it)
