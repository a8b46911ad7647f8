"""Wall detection: a straight line through the kept points of the side sector.

Representation
--------------
The lab report represents the wall as ``y = m*x + b`` in the robot frame (x forward,
y left), its distance as ``|b| / sqrt(1 + m^2)`` and the error as that distance minus
the desired distance (report eq. 2.1). That form cannot hold a wall perpendicular to x
(the front wall in a corner): ``m`` and ``b`` go to infinity.

What we chose: every fit works in **normal form** ``nx*x + ny*y = c`` with ``(nx, ny)``
a unit vector pointing from the robot toward the line and ``c >= 0`` the distance. The
normal form is exact for any orientation and is what distances to points use (the
safety controller's eq. 2.3 filter calls ``WallLine.point_distance``). ``m`` and ``b`` are
then derived, ``m = -nx/ny`` and ``b = c/ny``, with ``|m|`` clamped to ``FitParams.max_slope``
(100, i.e. within 0.6 deg of perpendicular); when clamped, ``b`` is set to
``sign(ny) * c * sqrt(1 + m^2)`` so that ``|b| / sqrt(1 + m^2)`` is still exactly the
distance. The sign of a nearly perpendicular line's ``m`` is decided by ``ny``, which
flips when the foot of the perpendicular crosses straight ahead; pass ``side`` and a
line within the clamp is resolved toward that side (left: ``ny -> +0``, so ``m -> -max``,
the wall turns right; right: ``m -> +max``), which is the direction a corner turns.

Fits (``method``)
-----------------
- ``"lsq"``: orthogonal (total) least squares, the principal axis of the points'
  covariance, closed form for 2x2. On points along one wall it gives the same line as
  the report's regression of y on x; unlike that regression it is the same in every
  frame and never degenerates, and over an L-shaped corner it rotates smoothly from the
  side wall toward the front wall as the front wall's share of the points grows (the
  report's corner behaviour).
- ``"huber"``: the same, iteratively reweighted (IRLS) with Huber weights on the
  perpendicular residuals, scale ``1.4826*MAD`` floored at ``min_scale``, threshold
  ``huber_k * scale`` (1.345: 95 % efficiency on Gaussian noise). Clutter (a door recess,
  a person by the wall, a noisy return) pulls linearly instead of quadratically, which
  is what caused the report's 3 m line spikes; a genuine front wall still pulls, so the
  line still turns into corners, only later.
- ``"ransac"``: ``ransac_iterations`` random point pairs, drawn from a ``numpy.random.Generator``
  passed in (deterministic given its seed); the pair with most points within
  ``ransac_threshold`` wins (ties: smaller sum of clipped residuals), then a TLS refit on
  its inliers. It ignores everything off the dominant wall, so at a corner it jumps from
  the side wall to the front wall when the front wall has more points.

Default: ``"huber"`` (as in ``firmware_host/config.py``). Evidence so far, from a
kinematic-bicycle run over exact ray-cast scans (20 Hz, 1 m/s, 2.5 m corridor, straight,
outer and inner 90-degree corners, both sides, sigma 1 cm, with and without 3 % random
spikes; not the scenario suite): at 1 m/s huber took every run (12 per set) and had
the smaller mean distance error of the two blending fits, lsq crashed once with
spikes; RANSAC crashed in 6-8 of 12 runs, all at corners, because its line jumps from
the side wall to the front wall (a jump in steering) and its sign there is set by a
sub-degree yaw. At 2 m/s all three failed some corners with the report's gains: that
is tuning for the scenario suite, which makes the final call; the method is a string,
so switching is a config change.

The sign of a near-perpendicular line: with ``side`` given, only lines within the slope
clamp are resolved toward the side (``wrong_side_deg = 0``). Forcing the side's sign
for a wider band (say 10-45 deg past perpendicular) made RANSAC take outer corners but
sent every method into the outer wall of inner corners, so it is off by default.

Cost: lsq is a handful of O(n) sums; huber at most ``huber_iterations`` of those;
ransac one ``iterations x n`` residual matrix (50 x 500 by default).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from control.messages import FloatArray
from control.scan_filter import median

FitMethod = Literal["lsq", "huber", "ransac"]
FIT_METHODS: tuple[str, ...] = ("lsq", "huber", "ransac")


@dataclass(frozen=True)
class FitParams:
    """Fit settings. ``method`` is the ``[follower] fit`` key; the rest are internal tuning."""

    method: str = "huber"
    max_slope: float = 100.0
    wrong_side_deg: float = 0.0
    huber_k: float = 1.345
    huber_iterations: int = 10
    min_scale: float = 0.01  # m; LIDAR noise floor for the residual scale
    ransac_iterations: int = 50
    ransac_threshold: float = 0.05  # m


@dataclass(frozen=True)
class WallLine:
    """A fitted wall, robot frame.

    ``y = m*x + b`` (the report's form, ``|m| <= max_slope``) and the exact normal form
    ``nx*x + ny*y = distance``. ``n_points`` points were fitted, ``n_inliers`` of them
    support the line (all for lsq, weight-1 points for huber, inliers for ransac);
    ``residual_std`` is the RMS perpendicular residual of the supporting points.
    ``stamp`` is the scan's stamp.
    """

    m: float
    b: float
    distance: float
    nx: float
    ny: float
    n_points: int
    n_inliers: int
    residual_std: float
    method: str = "lsq"
    stamp: float = 0.0

    def error(self, desired: float) -> float:
        """Distance minus the desired distance (report eq. 2.1); positive is too far."""
        return self.distance - desired

    @property
    def angle(self) -> float:
        """The wall's direction ``atan(m)`` in rad, in (-pi/2, pi/2); 0 is parallel."""
        return math.atan(self.m)

    def point_distance(self, x: FloatArray, y: FloatArray) -> FloatArray:
        """Perpendicular distance of points to the line (report eq. 2.3, exact form)."""
        d: FloatArray = np.abs(self.nx * x + self.ny * y - self.distance)
        return d

    def y_at(self, x: FloatArray) -> FloatArray:
        """The line's y at ``x`` from ``y = m*x + b`` (for drawing)."""
        y: FloatArray = self.m * x + self.b
        return y


def _tls(x: FloatArray, y: FloatArray, w: FloatArray | None = None) -> tuple[float, float, float]:
    """Weighted total least squares: ``(nx, ny, c)`` with ``c >= 0``."""
    if w is None:
        cx, cy = float(np.mean(x)), float(np.mean(y))
        dx, dy = x - cx, y - cy
        sxx, syy, sxy = float(dx @ dx), float(dy @ dy), float(dx @ dy)
    else:
        sw = float(np.sum(w))
        cx, cy = float(w @ x) / sw, float(w @ y) / sw
        dx, dy = x - cx, y - cy
        wdx = w * dx
        sxx, syy, sxy = float(wdx @ dx), float((w * dy) @ dy), float(wdx @ dy)
    # Direction of the principal axis; the normal is perpendicular to it.
    theta = 0.5 * math.atan2(2.0 * sxy, sxx - syy)
    nx, ny = -math.sin(theta), math.cos(theta)
    c = nx * cx + ny * cy
    if c < 0.0:
        nx, ny, c = -nx, -ny, -c
    return nx, ny, c


def _huber(x: FloatArray, y: FloatArray, p: FitParams) -> tuple[float, float, float, FloatArray]:
    nx, ny, c = _tls(x, y)
    w = np.ones(x.size, dtype=np.float64)
    for _ in range(p.huber_iterations):
        r = np.abs(nx * x + ny * y - c)
        scale = max(1.4826 * median(r), p.min_scale)
        delta = p.huber_k * scale
        w_new = np.minimum(1.0, delta / np.maximum(r, 1e-12))
        nx2, ny2, c2 = _tls(x, y, w_new)
        done = abs(c2 - c) < 1e-6 and abs(nx2 * ny - ny2 * nx) < 1e-6
        nx, ny, c, w = nx2, ny2, c2, w_new
        if done:
            break
    return nx, ny, c, w


def _ransac(
    x: FloatArray, y: FloatArray, p: FitParams, rng: np.random.Generator
) -> tuple[float, float, float, FloatArray]:
    n = x.size
    k = max(p.ransac_iterations, 1)
    i = rng.integers(0, n, size=k)
    j = (i + rng.integers(1, n, size=k)) % n  # never equal to i
    dx, dy = x[j] - x[i], y[j] - y[i]
    norm = np.hypot(dx, dy)
    good = norm > 1e-9  # coincident points define no line
    if not np.any(good):
        nx, ny, c = _tls(x, y)
        return nx, ny, c, np.ones(n, dtype=np.float64)
    i, dx, dy, norm = i[good], dx[good], dy[good], norm[good]
    nxs, nys = -dy / norm, dx / norm
    cs = nxs * x[i] + nys * y[i]
    resid = np.abs(np.outer(nxs, x) + np.outer(nys, y) - cs[:, None])
    inl = resid <= p.ransac_threshold
    counts = inl.sum(axis=1)
    cost = np.minimum(resid, p.ransac_threshold).sum(axis=1)
    best_count = counts.max()
    cand = np.flatnonzero(counts == best_count)
    best = int(cand[np.argmin(cost[cand])])
    mask = inl[best]
    if int(mask.sum()) >= 2:
        nx, ny, c = _tls(x[mask], y[mask])
        # Refit once on the refined line's inliers so the support is consistent.
        mask2 = np.abs(nx * x + ny * y - c) <= p.ransac_threshold
        if int(mask2.sum()) >= 2:
            mask = mask2
            nx, ny, c = _tls(x[mask], y[mask])
    else:
        nx, ny, c = float(nxs[best]), float(nys[best]), float(cs[best])
        if c < 0.0:
            nx, ny, c = -nx, -ny, -c
    return nx, ny, c, mask.astype(np.float64)


def slope_intercept(
    nx: float,
    ny: float,
    c: float,
    max_slope: float,
    side: str | None = None,
    wrong_side_deg: float = 0.0,
) -> tuple[float, float]:
    """``(m, b)`` of the line ``nx*x + ny*y = c`` with ``|m| <= max_slope`` (see module doc).

    With ``side``, a line ahead whose foot lies on the other side of straight ahead, by
    less than ``wrong_side_deg``, is given the side's limiting slope (left: ``-max_slope``,
    right: ``+max_slope``), as is any line within the clamp of perpendicular.
    """
    limit_ny = abs(nx) / max_slope  # |ny| below this is within the clamp
    force: float | None = None  # the sign of ny to use, when overriding
    if side in ("left", "right"):
        want = 1.0 if side == "left" else -1.0
        beyond = (
            nx > 0.0
            and ny * want < 0.0
            and abs(ny) < abs(nx) * math.tan(math.radians(wrong_side_deg))
        )
        if beyond or abs(ny) <= limit_ny:
            force = want
    elif abs(ny) <= limit_ny:
        force = 1.0 if ny >= 0.0 else -1.0
    if force is None:
        return -nx / ny, c / ny
    m = -math.copysign(max_slope, nx) * force
    b = force * c * math.sqrt(1.0 + m * m)
    return m, b


def fit_wall(
    x: FloatArray,
    y: FloatArray,
    params: FitParams | None = None,
    *,
    rng: np.random.Generator | None = None,
    side: str | None = None,
    stamp: float = 0.0,
) -> WallLine | None:
    """Fit a line to robot-frame points with ``params.method``; ``None`` if fewer than 2.

    ``rng`` is used by ``"ransac"`` only (a fresh ``default_rng(0)`` if not given, so the
    result is deterministic). ``side`` resolves the sign of ``m`` for a line within the
    slope clamp of perpendicular to x. Raises ``ValueError`` for an unknown method.
    """
    p = params or FitParams()
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if x.size < 2:
        return None
    if p.method == "lsq":
        nx, ny, c = _tls(x, y)
        w = np.ones(x.size, dtype=np.float64)
    elif p.method == "huber":
        nx, ny, c, w = _huber(x, y, p)
    elif p.method == "ransac":
        nx, ny, c, w = _ransac(x, y, p, rng if rng is not None else np.random.default_rng(0))
    else:
        raise ValueError(f"fit method must be one of {', '.join(FIT_METHODS)}; got {p.method!r}")
    r = nx * x + ny * y - c
    support = w >= 1.0 - 1e-12
    n_in = int(np.count_nonzero(support))
    spread = math.sqrt(float(np.mean(r[support] ** 2))) if n_in else 0.0
    m, b = slope_intercept(nx, ny, c, p.max_slope, side, p.wrong_side_deg)
    return WallLine(
        m=m,
        b=b,
        distance=c,
        nx=nx,
        ny=ny,
        n_points=int(x.size),
        n_inliers=n_in,
        residual_std=spread,
        method=p.method,
        stamp=stamp,
    )
