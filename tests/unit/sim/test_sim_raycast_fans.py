"""The fan path (``RayCaster.cast_fans``) equals the general 3-D path on the same rays."""

from __future__ import annotations

import math
from functools import cache

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.sim.obstacles import Obstacle, obstacle_arrays
from drivers.sim.raycast import RayCaster
from drivers.sim.world import World, load_world
from drivers.velodyne.models import get_model
from tests.conftest import find_data

VLP16_ELEVATIONS = np.radians(np.asarray(get_model("VLP-16").elevation_deg, dtype=np.float64))


@cache
def caster(name: str) -> RayCaster:
    """One caster per world (the grid's distance transform is built once)."""
    if name == "open_room+obstacles":
        # Walls taller than the highest sensor here, so the fan path (not its fallback)
        # meets obstacles seen from above as well as from below their tops.
        world = load_world("open_room", wall_height=1.5).with_obstacles(
            [
                Obstacle(radius=0.04, height=0.25, x=1.0, y=-0.5),  # a water bottle
                Obstacle(radius=0.3, height=1.7, x=-1.0, y=1.0),  # a person
                Obstacle(radius=0.2, height=0.4, path=[(0.0, -2.0, -1.0), (4.0, 2.0, -1.0)]),
                Obstacle(radius=0.5, height=0.7, x=2.0, y=2.0),
            ]
        )
    elif name == "building_31":
        world = load_world(find_data("maps/building_31.yaml"))
    elif name == "grid+segments":
        grid_world = load_world(find_data("maps/building_31.yaml"))
        x0, y0, x1, y1 = grid_world.bounds()
        cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
        segs = np.array([[cx - 5, cy - 3, cx + 5, cy - 3], [cx + 2, cy - 6, cx + 2, cy + 6]])
        world = World("mixed", segments=segs, grid=grid_world.grid, wall_height=0.6)
    else:
        world = load_world(name)
    return RayCaster(world)


def assert_fans_equal_general(
    c: RayCaster, origin: tuple[float, float, float], yaw: np.ndarray, elev: np.ndarray, t: float
) -> None:
    fans = c.cast_fans(origin, yaw, elev, t)
    general = c.cast(origin, np.repeat(yaw, elev.size), np.tile(elev, yaw.size), t)
    general = general.reshape(yaw.size, elev.size)
    assert fans.shape == general.shape
    np.testing.assert_array_equal(np.isinf(fans), np.isinf(general))
    finite = np.isfinite(general)
    np.testing.assert_allclose(fans[finite], general[finite], rtol=0.0, atol=1e-9)


WORLDS = ["hallway_loop", "open_room+obstacles", "long_corridor", "building_31", "grid+segments"]


@pytest.mark.parametrize("name", WORLDS)
@settings(max_examples=60, deadline=None)
@given(
    fx=st.floats(0.0, 1.0),
    fy=st.floats(0.0, 1.0),
    z=st.floats(0.0, 1.2),  # above the 0.6 m walls too: the fallback
    seed=st.integers(0, 2**32 - 1),
    t=st.floats(0.0, 5.0),
    vlp16=st.booleans(),
)
def test_cast_fans_equals_the_general_path(
    name: str, fx: float, fy: float, z: float, seed: int, t: float, vlp16: bool
) -> None:
    c = caster(name)
    x0, y0, x1, y1 = c.world.bounds()
    origin = (x0 + fx * (x1 - x0), y0 + fy * (y1 - y0), z)
    rng = np.random.default_rng(seed)
    yaw = rng.uniform(-math.pi, 2.0 * math.pi, 48)
    if c.world.obstacles:
        # Also aim at the obstacles (sides and tops), which random directions seldom hit.
        centres, radii, _h = obstacle_arrays(c.world.obstacles, t)
        dx, dy = centres[:, 0] - origin[0], centres[:, 1] - origin[1]
        spread = np.arcsin(np.minimum(1.0, radii / np.maximum(np.hypot(dx, dy), 1e-9)))
        aim = np.arctan2(dy, dx)[:, None] + spread[:, None] * rng.uniform(-1.2, 1.2, (1, 16))
        yaw = np.concatenate([yaw, aim.ravel()])
    # The VLP-16's elevations, or any (level and steep ones included).
    elev = VLP16_ELEVATIONS if vlp16 else np.concatenate([[0.0], rng.uniform(-0.6, 0.6, 7)])
    assert_fans_equal_general(c, origin, yaw, elev, t)


def test_fan_over_a_low_obstacle_sees_the_wall_behind() -> None:
    # A 0.25 m high obstacle (radius 0.1) 2 m ahead, a 0.6 m wall at 5 m; sensor at 0.15 m.
    world = World("w", segments=np.array([[5.0, -10.0, 5.0, 10.0]]), wall_height=0.6)
    world = world.with_obstacles([Obstacle(radius=0.1, height=0.25, x=2.0, y=0.0)])
    c = RayCaster(world)
    elev = np.radians([-1.0, 1.0, 5.0, 7.0])
    r = c.cast_fans((0.0, 0.0, 0.15), [0.0], elev)[0]
    # -1 and +1 deg: z(1.9 m) = 0.117 and 0.183 m, below the top: the obstacle's side.
    assert r[0] == pytest.approx(1.9 / math.cos(elev[0]))
    assert r[1] == pytest.approx(1.9 / math.cos(elev[1]))
    # +5 deg: z(1.9 m) = 0.316 m, over the obstacle; z(5 m) = 0.587 m: the wall behind.
    assert r[2] == pytest.approx(5.0 / math.cos(elev[2]))
    # +7 deg: z(5 m) = 0.764 m, over the wall, and nothing beyond.
    assert math.isinf(r[3])
