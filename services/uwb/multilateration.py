"""Multilateration of a UWB tag from two-way ranges to fixed anchors (positions m, ENU).

Gauss-Newton least squares on the range residuals rho_i - ||p - a_i||, warm-started from the previous
fix, with a closed-form linearised least-squares start when there is none or the warm start fails.
"3d" solves (x, y, z); "2.5d" holds z at a known altitude and solves (x, y), which is what a flat
anchor layout (all anchors at one height) allows.

The 2x2 / 3x3 normal equations are solved in Python scalars: for these sizes a call into LAPACK costs
more than the arithmetic, and a solve must stay well under the 50 ms of a 20 Hz fix.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from common.errors import ConfigError, GeometryError

log = logging.getLogger(__name__)

MODES = ("3d", "2.5d")
MIN_ANCHORS = {"3d": 4, "2.5d": 3}

# det(H) / (trace(H)/dim)^dim below this means the valid anchors give no fix: roughly a DOP > ~500.
_DEGENERATE_RATIO = 1e-6
_NAN3 = np.full(3, np.nan)
_NAN3.flags.writeable = False


@dataclass(frozen=True, slots=True)
class Fix:
    """One multilateration result. position m ENU (NaN when not ok); residual_rms m (RMS of the range
    residuals over the anchors used); n_used anchors went into it; reason "ok", "too_few_anchors",
    "degenerate" or "not_converged"; iterations of Gauss-Newton in the accepted run."""

    position: np.ndarray
    residual_rms: float
    n_used: int
    ok: bool
    reason: str
    iterations: int = 0


def _failed(reason: str, n_used: int) -> Fix:
    return Fix(_NAN3, math.nan, n_used, False, reason)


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


def _solve2(G: list[list[float]]) -> tuple[float, float, bool]:
    """Solve the 2x2 block of the augmented Gram matrix [[H, g], [g^T, .]] for H dp = g."""
    h00, h01, g0 = G[0]
    h11, g1 = G[1][1], G[1][2]
    det = h00 * h11 - h01 * h01
    tr = h00 + h11
    if not det > _DEGENERATE_RATIO * (0.5 * tr) ** 2:
        return 0.0, 0.0, False
    return (h11 * g0 - h01 * g1) / det, (h00 * g1 - h01 * g0) / det, True


def _solve3(G: list[list[float]]) -> tuple[float, float, float, bool]:
    """Solve the 3x3 block of the augmented Gram matrix for H dp = g (Cramer's rule, H symmetric)."""
    h00, h01, h02, g0 = G[0]
    h11, h12, g1 = G[1][1], G[1][2], G[1][3]
    h22, g2 = G[2][2], G[2][3]
    c00 = h11 * h22 - h12 * h12
    c01 = h02 * h12 - h01 * h22
    c02 = h01 * h12 - h02 * h11
    det = h00 * c00 + h01 * c01 + h02 * c02
    tr = h00 + h11 + h22
    if not det > _DEGENERATE_RATIO * (tr / 3.0) ** 3:
        return 0.0, 0.0, 0.0, False
    c11 = h00 * h22 - h02 * h02
    c12 = h01 * h02 - h00 * h12
    c22 = h00 * h11 - h01 * h01
    return ((c00 * g0 + c01 * g1 + c02 * g2) / det, (c01 * g0 + c11 * g1 + c12 * g2) / det,
            (c02 * g0 + c12 * g1 + c22 * g2) / det, True)


class Multilaterator:
    """Least-squares tag position from two-way ranges to `anchor_positions` ((n, 3), m, ENU).

    mode "3d" needs >= 4 valid ranges and non-coplanar anchors; "2.5d" holds z = known_altitude (m)
    and needs >= 3 valid ranges and anchors not collinear in xy. Layout problems raise GeometryError
    (ConfigError for malformed input) here; a solve that cannot give a fix returns ok False.

    max_iter caps Gauss-Newton; it stops when a step is shorter than tol (m). A warm-started solution
    whose residual RMS exceeds retry_residual (m) is solved again from the closed-form start and the
    better of the two kept (guards against a local minimum after a jump of the tag).
    """

    def __init__(self, anchor_positions: np.ndarray, mode: str = "3d", known_altitude: float = 1.0, *,
                 max_iter: int = 10, tol: float = 1e-6, retry_residual: float = 0.5,
                 planarity_tol: float = 0.01) -> None:
        if mode not in MODES:
            raise ConfigError(f"mode must be one of {MODES}, got {mode!r}")
        if not math.isfinite(known_altitude):
            raise ConfigError(f"known_altitude must be finite, got {known_altitude!r}")
        if max_iter < 1:
            raise ConfigError(f"max_iter must be >= 1, got {max_iter}")
        for name, v in (("tol", tol), ("retry_residual", retry_residual), ("planarity_tol", planarity_tol)):
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"{name} must be a positive finite number, got {v!r}")
        a = _check_anchors(anchor_positions)
        check_geometry(a, mode, planarity_tol)
        self.anchors = a
        self.anchors.flags.writeable = False
        self.mode = mode
        self.dim = 3 if mode == "3d" else 2
        self.known_altitude = float(known_altitude)
        self.min_anchors = MIN_ANCHORS[mode]
        self.max_iter = int(max_iter)
        self.tol = float(tol)
        self.retry_residual = float(retry_residual)
        self._last: np.ndarray | None = None
        # Per-anchor constants: squared vertical offset to a 2.5d tag, and the closed-form start's
        # |a|^2 / 2 (2.5d: minus a_z z, the known-altitude term).
        self._dz2 = (self.known_altitude - a[:, 2]) ** 2
        self._half_a2 = 0.5 * (a * a).sum(axis=1)
        if mode == "2.5d":
            self._half_a2 -= a[:, 2] * self.known_altitude

    @property
    def n_anchors(self) -> int:
        return len(self.anchors)

    @property
    def last_position(self) -> np.ndarray | None:
        """The last ok fix (m, ENU), the warm start of the next solve."""
        return None if self._last is None else self._last.copy()

    def reset(self) -> None:
        """Forget the warm start."""
        self._last = None

    def solve(self, ranges: np.ndarray, valid: np.ndarray, guess: np.ndarray | None = None) -> Fix:
        """Fix from `ranges` (m, one per anchor) where `valid`; a NaN, inf or negative range counts as
        not valid. `guess` (m, ENU) overrides the warm start (the previous ok fix)."""
        n = len(self.anchors)
        ranges = np.asarray(ranges, dtype=float)
        valid = np.asarray(valid, dtype=bool)
        if ranges.shape != (n,) or valid.shape != (n,):
            raise ConfigError(f"ranges and valid must have shape ({n},), got {ranges.shape} and {valid.shape}")
        use = valid & np.isfinite(ranges) & (ranges >= 0.0)
        m = int(np.count_nonzero(use))
        if m < self.min_anchors:
            return _failed("too_few_anchors", m)
        if m == n:
            A, rho = self.anchors, ranges
        else:
            A, rho = self.anchors[use], ranges[use]
        if guess is None:
            start = self._last
        else:
            start = np.asarray(guess, dtype=float).reshape(3)
            if not np.all(np.isfinite(start)):
                raise ConfigError(f"guess must be finite, got {start.tolist()}")
        first: Fix | None = None
        if start is not None:
            first = self._gauss_newton(A, rho, use, start)
            if first.ok and first.residual_rms <= self.retry_residual:
                self._last = first.position
                return first
        init = self._linear_start(A, rho, use)
        if init is None:
            best = first if first is not None and first.ok else _failed("degenerate", m)
        else:
            second = self._gauss_newton(A, rho, use, init)
            if first is not None and first.ok and (not second.ok or first.residual_rms <= second.residual_rms):
                best = first
            else:
                best = second
        if best.ok:
            self._last = best.position
        return best

    def _linear_start(self, A: np.ndarray, rho: np.ndarray, use: np.ndarray) -> np.ndarray | None:
        """Closed-form start: subtracting the mean of rho_i^2 = |p|^2 - 2 a_i.p + |a_i|^2 over the
        anchors removes |p|^2 and leaves (a_i - a_mean).p = b_i - b_mean, b_i = (|a_i|^2 - rho_i^2) / 2,
        solved in least squares (2.5d: the known z term moved to the right-hand side)."""
        dim = self.dim
        X = np.empty((len(rho), dim + 1))
        X[:, :dim] = A[:, :dim]
        np.subtract(self._half_a2[use], 0.5 * rho * rho, out=X[:, dim])
        X -= X.mean(axis=0)
        G = (X.T @ X).tolist()  # [[Ac^T Ac, Ac^T b], ...]
        if dim == 3:
            x, y, z, ok = _solve3(G)
            return np.array((x, y, z)) if ok else None
        x, y, ok = _solve2(G)
        return np.array((x, y, self.known_altitude)) if ok else None

    def _gauss_newton(self, A: np.ndarray, rho: np.ndarray, use: np.ndarray, start: np.ndarray) -> Fix:
        m = len(rho)
        # M = [J | r]: M^T M holds J^T J, J^T r and r^T r in one product.
        M = np.empty((m, self.dim + 1))
        if self.dim == 3:
            p = start.astype(float)
            for it in range(1, self.max_iter + 1):
                diff = p - A
                # A tag exactly on an anchor gives a NaN row: _solve3 reports it degenerate, and the
                # closed-form start takes over.
                d = np.sqrt((diff * diff).sum(axis=1))
                np.divide(diff, d[:, None], out=M[:, :3])
                np.subtract(rho, d, out=M[:, 3])
                G = (M.T @ M).tolist()
                dx, dy, dz, ok = _solve3(G)
                if not ok:
                    return _failed("degenerate", m)
                p = p + (dx, dy, dz)
                step2 = dx * dx + dy * dy + dz * dz
                if not math.isfinite(step2) or step2 > 1e12:
                    return _failed("not_converged", m)
                if step2 < self.tol * self.tol:
                    # r^T r at the last linearisation point: it differs from the final one by O(step^2).
                    return Fix(p, math.sqrt(G[3][3] / m), m, True, "ok", it)
            return _failed("not_converged", m)
        dz2 = self._dz2[use]
        Axy = A[:, :2]
        x, y = float(start[0]), float(start[1])
        pxy = np.array((x, y))
        for it in range(1, self.max_iter + 1):
            diff = pxy - Axy
            d = np.sqrt((diff * diff).sum(axis=1) + dz2)
            np.divide(diff, d[:, None], out=M[:, :2])
            np.subtract(rho, d, out=M[:, 2])
            G = (M.T @ M).tolist()
            dx, dy, ok = _solve2(G)
            if not ok:
                return _failed("degenerate", m)
            x += dx
            y += dy
            pxy = np.array((x, y))
            step2 = dx * dx + dy * dy
            if not math.isfinite(step2) or step2 > 1e12:
                return _failed("not_converged", m)
            if step2 < self.tol * self.tol:
                return Fix(np.array((x, y, self.known_altitude)), math.sqrt(G[2][2] / m), m, True, "ok", it)
        return _failed("not_converged", m)
