"""World loading: ROS map_server maps, TOML vector worlds and the built-in worlds."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from drivers.sim.raycast import RayCaster
from drivers.sim.world import (
    World,
    WorldError,
    builtin_worlds,
    load_map_yaml,
    load_world,
    parse_map_yaml,
)
from tests.conftest import find_data


def test_builtin_worlds_are_listed_and_load() -> None:
    names = builtin_worlds()
    assert {"hallway_loop", "long_corridor", "open_room"} <= set(names)
    for name in names:
        world = load_world(name)
        assert world.name == name
        assert world.segments.shape[0] > 0
        assert world.wall_height == pytest.approx(0.6)
        assert world.description


def test_unknown_world_names_the_builtins() -> None:
    with pytest.raises(WorldError, match="hallway_loop"):
        load_world("no_such_world")


@pytest.mark.parametrize("name", ["hallway_loop", "long_corridor", "open_room"])
def test_builtin_start_pose_is_free(name: str) -> None:
    world = load_world(name)
    caster = RayCaster(world)
    s = world.start
    # Level rays all round from the start at 0.15 m: every direction hits a wall (closed
    # world) and nothing is closer than 0.4 m (room for the car).
    yaw = np.linspace(-math.pi, math.pi, 721)
    r = caster.cast((s.x, s.y, 0.15), yaw, 0.0)
    assert np.all(np.isfinite(r))
    assert r.min() > 0.4


def _corridor_width(caster: RayCaster, x: float, y: float, heading: float) -> float:
    left = caster.cast((x, y, 0.15), [heading + math.pi / 2], 0.0)[0]
    right = caster.cast((x, y, 0.15), [heading - math.pi / 2], 0.0)[0]
    return float(left + right)


def test_hallway_loop_corridors_fit_wall_following_at_half_and_one_metre() -> None:
    world = load_world("hallway_loop")
    caster = RayCaster(world)
    # Mid-points of every straight leg of the centreline, with the leg's heading.
    centre = [(0, 0), (16, 0), (22, 1.6), (28, 1.6), (28, 12), (12, 12), (12, 7), (0, 7)]
    for (x0, y0), (x1, y1) in zip(centre, centre[1:] + centre[:1], strict=True):
        heading = math.atan2(y1 - y0, x1 - x0)
        width = _corridor_width(caster, 0.5 * (x0 + x1), 0.5 * (y0 + y1), heading)
        assert 2.0 <= width <= 2.5
        assert width - 1.0 - 0.15 > 0.5  # 1.0 m from one wall leaves room on the other
    assert world.recommended["direction"] == "counter-clockwise"


def test_hallway_loop_has_left_and_right_turns_and_a_shallow_one() -> None:
    world = load_world("hallway_loop")
    seg = world.segments
    headings = np.degrees(np.arctan2(seg[:, 3] - seg[:, 1], seg[:, 2] - seg[:, 0]))
    # The outer polyline (second half) turns: +15, -15, +90 x 3, -90, +90, +90 (CCW).
    outer = headings[8:]
    turns = np.mod(np.diff(np.append(outer, outer[0])) + 180.0, 360.0) - 180.0
    assert sorted(np.round(turns).astype(int).tolist()) == [-90, -15, 15, 90, 90, 90, 90, 90]


def test_toml_world_with_walls_polylines_and_obstacles(tmp_path: Path) -> None:
    p = tmp_path / "w.toml"
    p.write_text(
        """
name = "box"
wall_height = 1.5
walls = [[0.0, 0.0, 4.0, 0.0]]
polylines = [[[4.0, 0.0], [4.0, 3.0], [0.0, 3.0]]]
[start]
x = 1.0
y = 1.0
yaw = 0.5
[[obstacles]]
radius = 0.3
height = 1.0
path = [[0.0, 1.0, 2.0], [2.0, 3.0, 2.0]]
name = "walker"
"""
    )
    world = load_world(p)
    assert world.segments.shape == (3, 4)
    assert world.wall_height == 1.5
    assert (world.start.x, world.start.y, world.start.yaw) == (1.0, 1.0, 0.5)
    assert world.obstacle_ids() == ["walker"]
    assert world.obstacles[0].position(1.0) == pytest.approx((2.0, 2.0))
    assert world.bounds() == (0.0, 0.0, 4.0, 3.0)
    assert load_world(p, wall_height=0.3).wall_height == 0.3


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("walls = [[0, 0, 1]]", "rows of 4"),
        ("walls = [[0, 0, 1, 1]]\nwall_hieght = 2", "wall_hieght"),
        ("polylines = [[[0, 0]]]", "at least 2"),
        ("walls = [[0, 0, 1, 1]]\nwall_height = -1", "wall_height"),
        ("walls = [[0, 0, 1, 1]]\n[[obstacles]]\nradius = 0.0", "radius"),
        ("walls = [[0, 0, 1, 1]]\n[[obstacles]]\nradius = 1\nspeed = 2", "speed"),
        ("name = 'empty'", "needs walls"),
    ],
)
def test_bad_world_files_name_the_problem(tmp_path: Path, text: str, match: str) -> None:
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(WorldError, match=match):
        load_world(p)


def test_parse_map_yaml_handles_comments_lists_and_quotes() -> None:
    meta = parse_map_yaml(
        "image: 'map.pgm'  # the image\nresolution: 0.05\norigin: [-1.5, 2, 0.25]\n"
        "negate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\nmode: trinary\n"
    )
    assert meta == {
        "image": "map.pgm",
        "resolution": 0.05,
        "origin": [-1.5, 2, 0.25],
        "negate": 0,
        "occupied_thresh": 0.65,
        "free_thresh": 0.196,
        "mode": "trinary",
    }


def _write_map(tmp_path: Path, pixels: np.ndarray, yaml_extra: str = "", **origin: float) -> Path:
    Image.fromarray(pixels.astype(np.uint8), mode="L").save(tmp_path / "m.pgm")
    ox, oy, oyaw = origin.get("x", 0.0), origin.get("y", 0.0), origin.get("yaw", 0.0)
    y = tmp_path / "m.yaml"
    y.write_text(
        f"image: m.pgm\nresolution: 0.1\norigin: [{ox}, {oy}, {oyaw}]\n"
        f"occupied_thresh: 0.65\nfree_thresh: 0.196\n{yaml_extra}"
    )
    return y


def test_map_image_is_flipped_thresholded_and_placed_at_the_origin(tmp_path: Path) -> None:
    img = np.full((4, 6), 254, dtype=np.uint8)  # free
    img[0, 5] = 0  # top-right pixel: occupied (the largest x and y)
    img[3, 0] = 128  # bottom-left: unknown (p = 0.5)
    grid = load_map_yaml(_write_map(tmp_path, img, x=-1.0, y=2.0))
    assert grid.shape == (4, 6)
    assert grid.occupied.sum() == 1
    assert grid.occupied[3, 5]  # row 3 of the grid = image row 0
    assert grid.unknown is not None and grid.unknown[0, 0]
    assert bool(grid.is_occupied(-1.0 + 0.55, 2.0 + 0.35))
    assert not bool(grid.is_occupied(-1.0 + 0.55, 2.0 + 0.25))
    assert grid.bounds() == pytest.approx((-1.0, 2.0, -0.4, 2.4))
    assert load_map_yaml(tmp_path / "m.yaml", unknown_occupied=True).occupied.sum() == 2


def test_map_negate_and_origin_yaw(tmp_path: Path) -> None:
    img = np.zeros((2, 2), dtype=np.uint8)
    img[1, 1] = 255  # with negate, white is occupied
    grid = load_map_yaml(_write_map(tmp_path, img, "negate: 1\n", x=1.0, y=1.0, yaw=math.pi / 2))
    assert grid.occupied.sum() == 1 and grid.occupied[0, 1]
    # Grid x runs along world +y when the origin is yawed by 90 degrees.
    assert bool(grid.is_occupied(1.0 - 0.05, 1.0 + 0.15))
    assert not bool(grid.is_occupied(1.0 + 0.15, 1.0 + 0.05))


def test_missing_map_keys_are_reported(tmp_path: Path) -> None:
    y = tmp_path / "m.yaml"
    y.write_text("image: m.pgm\nresolution: 0.1\n")
    with pytest.raises(WorldError, match="origin"):
        load_map_yaml(y)


def test_building_31_map_loads() -> None:
    path = find_data("maps/building_31.yaml")
    world = load_world(path)
    assert isinstance(world, World) and world.grid is not None
    grid = world.grid
    assert grid.shape == (648, 693)
    assert grid.resolution == pytest.approx(0.05)
    assert grid.origin == (-26.0, -11.0, 0.0)
    assert world.bounds() == pytest.approx((-26.0, -11.0, -26.0 + 693 * 0.05, -11.0 + 648 * 0.05))
    frac = grid.occupied.mean()
    assert 0.01 < frac < 0.2  # walls, not a solid block or an empty image
    # The image's top row is the grid's last row: compare with the raw pixels.
    raw = np.asarray(Image.open(path.parent / "building_31.png"))
    p = (255.0 - raw) / 255.0
    assert np.array_equal(grid.occupied, (p > 0.65)[::-1])
