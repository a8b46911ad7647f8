"""Ray casting against analytic answers: walls, the floor, low walls, grids, obstacles."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from drivers.sim.obstacles import Obstacle
from drivers.sim.raycast import RayCaster, ray_windows
from drivers.sim.world import OccupancyGrid, World, load_world
from tests.conftest import find_data


def wall_world(distance: float = 5.0, height: float = 0.6) -> World:
    """One long wall across +x at x = distance."""
    return World("wall", segments=np.array([[distance, -50.0, distance, 50.0]]), wall_height=height)


def test_level_ray_hits_a_wall_at_its_distance() -> None:
    caster = RayCaster(wall_world(5.0))
    r = caster.cast((0.0, 0.0, 0.15), [0.0, math.radians(30.0), math.pi], 0.0)
    assert r[0] == pytest.approx(5.0)
    assert r[1] == pytest.approx(5.0 / math.cos(math.radians(30.0)))
    assert math.isinf(r[2])  # nothing behind


@pytest.mark.parametrize("elev_deg", [1.0, 3.0, 5.0])
def test_inclined_ray_below_the_wall_top_returns_the_3d_range(elev_deg: float) -> None:
    caster = RayCaster(wall_world(5.0, height=0.6))
    phi = math.radians(elev_deg)
    r = caster.cast((0.0, 0.0, 0.15), [0.0], [phi])[0]
    if 0.15 + 5.0 * math.tan(phi) <= 0.6:
        assert r == pytest.approx(5.0 / math.cos(phi))
    else:
        assert math.isinf(r)  # passes over the wall, and there is nothing beyond


def test_upward_ray_passes_over_the_wall() -> None:
    caster = RayCaster(wall_world(5.0, height=0.6))
    r = caster.cast((0.0, 0.0, 0.15), [0.0], [math.radians(7.0)])[0]  # z(5 m) = 0.76 m
    assert math.isinf(r)


@pytest.mark.parametrize("elev_deg", [-15.0, -7.0, -3.0, -1.0])
def test_downward_rays_hit_the_floor_before_a_far_wall(elev_deg: float) -> None:
    caster = RayCaster(wall_world(50.0))
    phi = math.radians(elev_deg)
    r = caster.cast((0.0, 0.0, 0.15), [0.0], [phi])[0]
    assert r == pytest.approx(0.15 / math.sin(-phi))


def test_downward_ray_hits_a_near_wall_before_the_floor() -> None:
    caster = RayCaster(wall_world(2.0))
    phi = math.radians(-3.0)  # floor at 2.86 m horizontally
    r = caster.cast((0.0, 0.0, 0.15), [0.0], [phi])[0]
    assert r == pytest.approx(2.0 / math.cos(phi))


def test_wall_lower_than_the_sensor() -> None:
    # Sensor at 1.0 m, wall 0.5 m high at 3 m.
    caster = RayCaster(wall_world(3.0, height=0.5))
    level, steep, shallow = caster.cast(
        (0.0, 0.0, 1.0), [0.0, 0.0, 0.0], [0.0, math.radians(-15.0), math.radians(-5.0)]
    )
    assert math.isinf(level)  # over the wall
    # -15 deg: z(3 m) = 1 - 3 tan 15 = 0.196 <= 0.5: hits the wall's face.
    assert steep == pytest.approx(3.0 / math.cos(math.radians(15.0)))
    # -5 deg: z(3 m) = 0.74 > 0.5: over the wall, then the floor at 1/tan 5 = 11.4 m.
    assert shallow == pytest.approx(1.0 / math.sin(math.radians(5.0)))


def test_ray_windows() -> None:
    lo, hi = ray_windows(0.15, np.tan(np.radians([0.0, 10.0, -10.0])), 0.6)
    assert lo.tolist() == [0.0, 0.0, 0.0]
    assert hi[0] == math.inf
    assert hi[1] == pytest.approx(0.45 / math.tan(math.radians(10.0)))
    assert hi[2] == pytest.approx(0.15 / math.tan(math.radians(10.0)))
    lo, hi = ray_windows(1.0, np.tan(np.radians([0.0, -10.0])), 0.5)
    assert lo[0] > hi[0]  # level ray above the wall: empty
    assert lo[1] == pytest.approx(0.5 / math.tan(math.radians(10.0)))


def test_max_range_limits_returns() -> None:
    caster = RayCaster(wall_world(50.0), max_range=20.0)
    assert math.isinf(caster.cast((0.0, 0.0, 0.15), [0.0], 0.0)[0])


segment_st = st.tuples(*(st.floats(-10.0, 10.0) for _ in range(4)))


@settings(max_examples=100, deadline=None)
@given(
    segs=st.lists(segment_st, min_size=33, max_size=60),
    ox=st.floats(-3.0, 3.0),
    oy=st.floats(-3.0, 3.0),
    oz=st.floats(0.0, 1.0),
)
def test_angular_cull_matches_brute_force(
    segs: list[tuple[float, float, float, float]], ox: float, oy: float, oz: float
) -> None:
    seg = np.array(segs)
    # Degenerate geometry (a sensor on a wall, zero-length walls) is excluded: there a
    # ray "hits" at t = 0 in every direction, which only the brute force reports.
    a, b = seg[:, :2], seg[:, 2:]
    e = b - a
    length2 = (e**2).sum(axis=1)
    assume(np.all(length2 > 1e-6))
    s = np.clip((((ox, oy) - a) * e).sum(axis=1) / length2, 0.0, 1.0)
    assume(np.all(np.hypot(*(a + s[:, None] * e - (ox, oy)).T) > 1e-3))
    world = World("random", segments=seg, wall_height=0.6)
    rng = np.random.default_rng(0)
    yaw = rng.uniform(-math.pi, math.pi, 500)
    elev = rng.uniform(-0.3, 0.3, 500)
    brute = RayCaster(world, cull_threshold=10**12).cast((ox, oy, oz), yaw, elev)
    culled = RayCaster(world, cull_threshold=0, sector_count=16).cast((ox, oy, oz), yaw, elev)
    np.testing.assert_allclose(culled, brute, rtol=1e-9)


def room_grid(res: float = 0.05) -> OccupancyGrid:
    """A 10 x 6 m room with one-cell walls, its inner faces at x = 0, 10 and y = 0, 6."""
    nx, ny = round(10.0 / res) + 2, round(6.0 / res) + 2
    occ = np.zeros((ny, nx), dtype=bool)
    occ[0, :] = occ[-1, :] = True
    occ[:, 0] = occ[:, -1] = True
    return OccupancyGrid(occ, res, origin=(-res, -res, 0.0))


def test_grid_sphere_tracing_matches_the_room_geometry() -> None:
    world = World("room", grid=room_grid())
    caster = RayCaster(world)
    ox, oy = 3.0, 2.0
    yaw = np.linspace(-math.pi, math.pi, 3600, endpoint=False)
    r = caster.cast((ox, oy, 0.15), yaw, 0.0)
    c, s = np.cos(yaw), np.sin(yaw)
    with np.errstate(divide="ignore"):
        tx = np.where(c > 0, (10.0 - ox) / c, np.where(c < 0, -ox / c, np.inf))
        ty = np.where(s > 0, (6.0 - oy) / s, np.where(s < 0, -oy / s, np.inf))
    expected = np.minimum(tx, ty)
    err = np.abs(r - expected)
    # A pixelised wall: within a cell, except near the corners where a grazing ray may
    # clip a cell corner.
    assert np.median(err) < 0.01
    assert np.percentile(err, 99) < 0.05


def test_grid_with_origin_yaw_and_3d_windows() -> None:
    g = room_grid()
    yawed = OccupancyGrid(g.occupied, g.resolution, origin=(0.0, 0.0, math.pi / 2))
    caster = RayCaster(World("yawed", grid=yawed, wall_height=0.6))
    # Grid (u, v) is world (-v, u): the inner faces, at u, v = 0.05 (one wall cell) and
    # u = 10.05, v = 6.05, are at world y = 0.05 and 10.05, x = -0.05 and -6.05.
    pos = (-2.0, 3.0, 0.15)
    r = caster.cast(pos, [math.pi / 2, 0.0, math.pi / 2], [0.0, 0.0, math.radians(10.0)])
    assert r[0] == pytest.approx(7.05, abs=0.01)
    assert r[1] == pytest.approx(1.95, abs=0.01)
    assert math.isinf(r[2])  # upward ray passes over the 0.6 m wall 7 m away


def test_building_31_grid_hits_are_on_occupied_cells() -> None:
    world = load_world(find_data("maps/building_31.yaml"))
    assert world.grid is not None
    caster = RayCaster(world)
    origin = (0.0, 0.0, 0.15)
    assert not world.grid.is_occupied(0.0, 0.0)
    yaw = np.radians(np.arange(0.0, 360.0, 0.2))
    r = caster.cast(origin, yaw, 0.0)
    hit = np.isfinite(r)
    assert hit.mean() > 0.9
    # Just beyond each hit is an occupied cell; just before it is free space.
    res = world.grid.resolution
    beyond = world.grid.is_occupied(
        np.cos(yaw[hit]) * (r[hit] + 0.3 * res), np.sin(yaw[hit]) * (r[hit] + 0.3 * res)
    )
    before = world.grid.is_occupied(
        np.cos(yaw[hit]) * (r[hit] - 0.3 * res), np.sin(yaw[hit]) * (r[hit] - 0.3 * res)
    )
    assert beyond.mean() > 0.97
    assert before.mean() < 0.03


def test_mixed_world_takes_the_nearest_of_grid_and_segments() -> None:
    world = World("mixed", grid=room_grid(), segments=np.array([[5.0, -1.0, 5.0, 7.0]]))
    r = RayCaster(world).cast((3.0, 2.0, 0.15), [0.0, math.pi], 0.0)
    assert r[0] == pytest.approx(2.0)
    assert r[1] == pytest.approx(3.0, abs=0.03)


def test_water_bottle_is_hit_by_a_0_2_degree_azimuth_grid() -> None:
    bottle = Obstacle(radius=0.04, height=0.25, x=3.0, y=0.0)
    world = World("bottle", segments=np.zeros((0, 4)), obstacles=(bottle,))
    caster = RayCaster(world)
    yaw = np.radians(np.arange(-180.0, 180.0, 0.2) + 0.037)  # off-grid phase
    for elev in (-1.0, 1.0):
        r = caster.cast((0.0, 0.0, 0.15), yaw, math.radians(elev))
        hits = np.isfinite(r) & (r < 5.0)
        # Angular width 2 * asin(0.04 / 3) = 1.53 deg: 7 or 8 rays at 0.2 deg.
        assert 7 <= hits.sum() <= 8
        assert np.min(r[hits]) == pytest.approx(
            (3.0 - 0.04) / math.cos(math.radians(elev)), abs=1e-3
        )


def test_moving_obstacle_is_hit_where_it_is_at_time_t() -> None:
    walker = Obstacle(radius=0.25, height=1.7, path=[(0.0, 4.0, -3.0), (3.0, 4.0, 3.0)])
    caster = RayCaster(World("walk", segments=np.zeros((0, 4)), obstacles=(walker,)))
    assert math.isinf(caster.cast((0.0, 0.0, 0.5), [0.0], 0.0, t=0.0)[0])
    assert caster.cast((0.0, 0.0, 0.5), [0.0], 0.0, t=1.5)[0] == pytest.approx(3.75)
    assert math.isinf(caster.cast((0.0, 0.0, 0.5), [0.0], 0.0, t=1.5, obstacles=False)[0])


def test_obstacle_height_top_and_sensor_inside() -> None:
    low = Obstacle(radius=0.5, height=0.3, x=2.0, y=0.0)
    caster = RayCaster(World("low", segments=np.zeros((0, 4)), obstacles=(low,)))
    # Sensor at 1 m: the level ray passes over the 0.3 m stool ...
    assert math.isinf(caster.cast((0.0, 0.0, 1.0), [0.0], 0.0)[0])
    # ... a -25 deg ray descends to 0.3 m at 1.50 m (inside the stool): its top.
    phi = math.radians(-25.0)
    t_top = 0.7 / math.tan(-phi)
    r = caster.cast((0.0, 0.0, 1.0), [0.0], [phi])[0]
    assert r == pytest.approx(t_top / math.cos(phi))
    # A sensor inside an obstacle ignores it (it would be the car itself).
    assert math.isinf(caster.cast((2.0, 0.0, 0.15), [0.0], 0.0)[0])


def test_hallway_full_rotation_shape_and_returns() -> None:
    world = load_world("hallway_loop")
    caster = RayCaster(world)
    elev = np.radians([-15, 1, -13, 3, -11, 5, -9, 7, -7, 9, -5, 11, -3, 13, -1, 15])
    yaw = np.repeat(np.radians(np.arange(1800) * 0.2), 16)
    r = caster.cast((2.0, 0.0, 0.15), yaw, np.tile(elev, 1800))
    assert r.shape == (28800,)
    assert np.all(np.isfinite(r[np.tile(elev < 0, 1800)]))  # down rings: wall or floor
