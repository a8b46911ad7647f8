"""Line fits: known answers, the sign of m, corners, degeneracy, robustness."""

from __future__ import annotations

import math

import numpy as np
import pytest

from control.scan_filter import ScanFilter, Side
from control.wall_fit import FIT_METHODS, FitParams, WallLine, fit_wall, slope_intercept

from .synth import Segment, corner, make_scan, rotated_wall, wall


def _fit(segments: list[Segment], side: str, method: str, noise: float = 0.0) -> WallLine:
    sd: Side = "left" if side == "left" else "right"
    pts = ScanFilter.for_side(sd)(make_scan(segments, noise=noise))
    assert pts is not None
    line = fit_wall(pts.x, pts.y, FitParams(method=method), side=side)
    assert line is not None
    return line


@pytest.mark.parametrize("method", FIT_METHODS)
@pytest.mark.parametrize(("side", "y"), [("left", 0.8), ("right", -1.3)])
def test_parallel_wall_distance(method: str, side: str, y: float) -> None:
    line = _fit([wall(y)], side, method, noise=0.01)
    assert line.m == pytest.approx(0.0, abs=0.02)
    assert line.distance == pytest.approx(abs(y), abs=0.02)
    assert math.copysign(1.0, line.b) == math.copysign(1.0, y)
    assert line.error(1.0) == pytest.approx(line.distance - 1.0)
    assert line.residual_std < 0.03


@pytest.mark.parametrize("method", FIT_METHODS)
def test_parallel_walls_on_both_sides(method: str) -> None:
    # A corridor: the left wall at 1.5 m, the right one at 1.0 m. The left sector's
    # front part sees some of the right wall; the fit still finds each side's wall.
    segs = [wall(1.5), wall(-1.0)]
    left = _fit(segs, "left", method)
    right = _fit(segs, "right", method)
    assert left.b > 0 > right.b
    tol = 0.02 if method == "ransac" else 0.35
    assert left.distance == pytest.approx(1.5, abs=tol)
    assert right.distance == pytest.approx(1.0, abs=tol)


@pytest.mark.parametrize("method", FIT_METHODS)
@pytest.mark.parametrize("yaw_deg", [-20.0, -8.0, 8.0, 20.0])
def test_angled_wall_sign_of_m(method: str, yaw_deg: float) -> None:
    yaw = math.radians(yaw_deg)
    # Car yawed left (yaw > 0) sees the wall rotated clockwise: y = b - tan(yaw) x.
    for side, y in (("left", 1.0), ("right", -1.0)):
        line = _fit([rotated_wall(y, yaw)], side, method)
        assert line.m == pytest.approx(-math.tan(yaw), abs=0.01)
        assert line.distance == pytest.approx(1.0, abs=0.01)


@pytest.mark.parametrize("method", ["lsq", "huber"])
@pytest.mark.parametrize("side", ["left", "right"])
def test_line_rotates_toward_the_front_wall_in_a_corner(method: str, side: str) -> None:
    s = 1.0 if side == "left" else -1.0
    slopes = [_fit(corner(side, front), side, method).m * s for front in (12.0, 3.0, 1.5, 1.0)]
    # Far from the corner the line is the side wall; near it the line turns away from
    # the followed side (left wall: m < 0, the corner turns right).
    assert abs(slopes[0]) < 0.05
    # At 3 m the front wall pulls less than it did before the side filter dropped points
    # > 0.5 m across the centreline (scan_filter step 4): about -0.2 (huber), -0.27 (lsq).
    assert slopes[1] < -0.15
    assert slopes[2] < slopes[1]
    assert slopes[3] < -1.0
    near = _fit(corner(side, 1.0), side, method)
    assert near.distance < 1.0  # and the line is nearer than the side wall was


@pytest.mark.parametrize("side", ["left", "right"])
def test_ransac_switches_to_the_front_wall(side: str) -> None:
    s = 1.0 if side == "left" else -1.0
    far = _fit(corner(side, 6.0), side, "ransac")
    near = _fit(corner(side, 1.2), side, "ransac")
    assert far.m == pytest.approx(0.0, abs=0.01)
    assert far.distance == pytest.approx(1.0, abs=0.01)
    assert near.m * s <= -50.0  # the front wall, perpendicular to x
    assert near.distance == pytest.approx(1.2, abs=0.02)


@pytest.mark.parametrize("method", FIT_METHODS)
def test_perpendicular_wall_is_finite_and_side_resolved(method: str) -> None:
    y = np.linspace(-1.0, 1.0, 50)
    x = np.full_like(y, 2.0)
    for side, sign in (("left", -1.0), ("right", 1.0)):
        line = fit_wall(x, y, FitParams(method=method, max_slope=100.0), side=side)
        assert line is not None
        assert line.m == sign * 100.0
        assert math.isfinite(line.b)
        assert abs(line.b) / math.sqrt(1 + line.m**2) == pytest.approx(2.0)
        assert line.distance == pytest.approx(2.0)
        np.testing.assert_allclose(line.point_distance(x, y), 0.0, atol=1e-9)
    assert (fit_wall(x, y) or pytest.fail()).m in (-100.0, 100.0)


def test_slope_intercept_round_trip() -> None:
    for m, b in ((0.3, 1.2), (-2.0, -0.7), (0.0, 0.5)):
        nrm = math.hypot(m, 1.0)
        nx, ny, c = -m / nrm, 1 / nrm, b / nrm
        if c < 0:
            nx, ny, c = -nx, -ny, -c
        m2, b2 = slope_intercept(nx, ny, c, 100.0)
        assert (m2, b2) == pytest.approx((m, b))


def test_point_distance_is_eq_2_3() -> None:
    x = np.array([0.0, 1.0, 2.0, 3.0])
    y = 0.5 * x + 1.0 + np.array([0.0, 0.1, -0.1, 0.0])
    line = fit_wall(x, y, FitParams(method="lsq"))
    assert line is not None
    px, py = np.array([0.0, 2.0]), np.array([0.0, 3.0])
    report = np.abs(line.m * px - py + line.b) / math.sqrt(line.m**2 + 1)
    np.testing.assert_allclose(line.point_distance(px, py), report, atol=1e-12)


def test_robust_fits_resist_clutter() -> None:
    rng = np.random.default_rng(3)
    xw = np.linspace(0.2, 3.0, 200)
    yw = 1.0 + rng.normal(0, 0.01, xw.size)
    xc = np.linspace(1.0, 1.6, 60)  # a person standing 0.5 m off the wall
    yc = np.full_like(xc, 0.5)
    x, y = np.concatenate([xw, xc]), np.concatenate([yw, yc])
    err = {}
    for method in FIT_METHODS:
        line = fit_wall(x, y, FitParams(method=method), rng=np.random.default_rng(0))
        assert line is not None
        err[method] = abs(line.distance - 1.0) + abs(line.m)
    assert err["ransac"] < 0.02
    assert err["huber"] < err["lsq"]
    ransac = fit_wall(x, y, FitParams(method="ransac"), rng=np.random.default_rng(0))
    assert ransac is not None and ransac.n_inliers < ransac.n_points


def test_ransac_is_deterministic_given_the_rng() -> None:
    rng = np.random.default_rng(9)
    x = rng.uniform(0, 3, 300)
    y = 0.2 * x + 1 + rng.normal(0, 0.05, 300)
    a = fit_wall(x, y, FitParams(method="ransac"), rng=np.random.default_rng(42))
    b = fit_wall(x, y, FitParams(method="ransac"), rng=np.random.default_rng(42))
    assert a == b


def test_too_few_points_and_bad_method() -> None:
    assert fit_wall(np.array([1.0]), np.array([1.0])) is None
    with pytest.raises(ValueError, match="fit method"):
        fit_wall(np.array([1.0, 2.0]), np.array([1.0, 1.0]), FitParams(method="spline"))
    same = fit_wall(np.array([1.0, 1.0, 1.0]), np.array([2.0, 2.0, 2.0]))
    assert same is not None and math.isfinite(same.m) and math.isfinite(same.b)
