"""The simulated car's world: walls (vector segments and/or an occupancy grid) and obstacles.

Two kinds of static geometry, which a world may combine:

- **Vector walls**: line segments ``(x0, y0, x1, y1)`` in metres, world frame. In a TOML
  world file they are ``walls = [[x0, y0, x1, y1], ...]`` and/or
  ``polylines = [[[x, y], [x, y], ...], ...]`` (a polyline whose last point repeats the
  first is closed). Ray casting intersects them exactly.
- **Occupancy grids**: ROS ``map_server`` maps (a YAML file naming a PGM/PNG image with
  ``resolution``, ``origin: [x, y, yaw]``, ``occupied_thresh``, ``free_thresh`` and
  ``negate``). Ray casting sphere-traces their distance transform.

Every wall has the same finite height (``wall_height``, default 0.6 m) and stands on the
floor (z = 0), so a downward ray that misses the walls hits the floor and an upward ray can
pass over a wall. Obstacles (:class:`~drivers.sim.obstacles.Obstacle`) are vertical
cylinders with scripted motion.

A world file (TOML)::

    name = "my_world"
    description = "free text"
    wall_height = 0.6          # m
    walls = [[0.0, -1.1, 40.0, -1.1]]
    polylines = [[[0.0, 1.1], [40.0, 1.1]]]
    map = "relative/or/absolute/map.yaml"    # optional occupancy grid
    [start]                    # recommended start pose (m, m, rad); yaw is the direction
    x = 0.0
    y = 0.0
    yaw = 0.0
    [recommended]              # free-form hints for scenarios (side, distance, ...)
    side = "right"
    [[obstacles]]              # see drivers.sim.obstacles.Obstacle
    radius = 0.25
    height = 1.7
    path = [[0.0, 5.0, -3.0], [4.0, 5.0, 0.0]]

Built-in worlds ship as ``drivers/sim/worlds/<name>.toml``: :func:`builtin_worlds` lists
them and :func:`load_world` accepts a built-in name or a path to a ``.toml`` world or a
``.yaml`` map.
"""

from __future__ import annotations

import dataclasses
import math
import re
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from drivers.sim.obstacles import Obstacle

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on Python 3.10 (JetPack 6)
    import tomli as tomllib

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

DEFAULT_WALL_HEIGHT = 0.6
"""m; the default height of every wall (the downward rings hit the floor beyond it)."""


class WorldError(ValueError):
    """A world or map file that cannot be used; the message names the file and the key."""


@dataclass(frozen=True)
class Pose2D:
    """A planar pose: position (m) and yaw (rad, counter-clockwise from the world's x)."""

    x: float = 0.0
    y: float = 0.0
    yaw: float = 0.0


@dataclass(frozen=True, eq=False)
class OccupancyGrid:
    """An occupancy grid in the world frame.

    ``occupied[iy, ix]`` is True for cells that block rays and the car. Row ``iy = 0`` is
    the row nearest the origin (the *bottom* of the ROS map image: the image is flipped
    on load). Cell ``(ix, iy)`` covers grid coordinates ``[ix, ix+1) x [iy, iy+1)``
    (in cells); the grid frame sits at ``origin`` (x, y, yaw) in the world, as in
    ``map_server``. ``unknown`` marks the cells between the free and occupied thresholds.
    """

    occupied: BoolArray
    resolution: float
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    unknown: BoolArray | None = None
    source: str = ""

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, columns) = (ny, nx)."""
        return (int(self.occupied.shape[0]), int(self.occupied.shape[1]))

    def world_to_grid(
        self, x: FloatArray | float, y: FloatArray | float
    ) -> tuple[FloatArray, FloatArray]:
        """Continuous grid coordinates (in cells) of world points; floor() gives the cell."""
        ox, oy, oyaw = self.origin
        c, s = math.cos(oyaw), math.sin(oyaw)
        dx = np.asarray(x, dtype=np.float64) - ox
        dy = np.asarray(y, dtype=np.float64) - oy
        return (c * dx + s * dy) / self.resolution, (-s * dx + c * dy) / self.resolution

    def grid_to_world(
        self, gx: FloatArray | float, gy: FloatArray | float
    ) -> tuple[FloatArray, FloatArray]:
        """World coordinates of continuous grid coordinates (cells)."""
        ox, oy, oyaw = self.origin
        c, s = math.cos(oyaw), math.sin(oyaw)
        u = np.asarray(gx, dtype=np.float64) * self.resolution
        v = np.asarray(gy, dtype=np.float64) * self.resolution
        return ox + c * u - s * v, oy + s * u + c * v

    def is_occupied(self, x: FloatArray | float, y: FloatArray | float) -> BoolArray:
        """True where a world point falls in an occupied cell (outside the grid: False)."""
        gx, gy = self.world_to_grid(x, y)
        ix = np.floor(gx).astype(np.int64)
        iy = np.floor(gy).astype(np.int64)
        ny, nx = self.shape
        inside = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
        out = np.zeros(np.shape(ix), dtype=np.bool_)
        out[inside] = self.occupied[iy[inside], ix[inside]]
        return out

    def bounds(self) -> tuple[float, float, float, float]:
        """The world-frame bounding box (xmin, ymin, xmax, ymax) of the whole grid."""
        ny, nx = self.shape
        wx, wy = self.grid_to_world(np.array([0.0, nx, nx, 0.0]), np.array([0.0, 0.0, ny, ny]))
        return (float(wx.min()), float(wy.min()), float(wx.max()), float(wy.max()))


@dataclass(frozen=True, eq=False)
class World:
    """Static walls (``segments`` (N, 4) and/or ``grid``), wall height and obstacles.

    ``start`` is the recommended start pose of the robot origin (its yaw is the
    recommended direction of travel) and ``recommended`` holds free-form hints from the
    world file (for instance the side to follow).
    """

    name: str
    segments: FloatArray = field(default_factory=lambda: np.zeros((0, 4), dtype=np.float64))
    grid: OccupancyGrid | None = None
    wall_height: float = DEFAULT_WALL_HEIGHT
    obstacles: tuple[Obstacle, ...] = ()
    start: Pose2D = Pose2D()
    description: str = ""
    recommended: Mapping[str, Any] = field(default_factory=dict)
    source: str = ""

    def __post_init__(self) -> None:
        seg = np.ascontiguousarray(self.segments, dtype=np.float64).reshape(-1, 4)
        if not np.all(np.isfinite(seg)):
            raise WorldError(f"{self.name}: wall coordinates must be finite")
        object.__setattr__(self, "segments", seg)
        object.__setattr__(self, "obstacles", tuple(self.obstacles))
        if not (math.isfinite(self.wall_height) and self.wall_height > 0.0):
            raise WorldError(f"{self.name}: wall_height must be a finite number > 0 m")

    def with_obstacles(self, obstacles: Sequence[Obstacle], *, replace: bool = False) -> World:
        """A copy with ``obstacles`` added (or, with ``replace``, instead of the current ones)."""
        new = tuple(obstacles) if replace else (*self.obstacles, *obstacles)
        return dataclasses.replace(self, obstacles=new)

    def obstacle_ids(self) -> list[str]:
        """The id of each obstacle: its name, or its index when it has none."""
        return [o.name or str(i) for i, o in enumerate(self.obstacles)]

    def bounds(self) -> tuple[float, float, float, float]:
        """World-frame bounding box (xmin, ymin, xmax, ymax) of the static geometry."""
        boxes: list[tuple[float, float, float, float]] = []
        if self.segments.shape[0]:
            xs = self.segments[:, [0, 2]]
            ys = self.segments[:, [1, 3]]
            boxes.append((float(xs.min()), float(ys.min()), float(xs.max()), float(ys.max())))
        if self.grid is not None:
            boxes.append(self.grid.bounds())
        if not boxes:
            return (0.0, 0.0, 0.0, 0.0)
        arr = np.array(boxes)
        return (
            float(arr[:, 0].min()),
            float(arr[:, 1].min()),
            float(arr[:, 2].max()),
            float(arr[:, 3].max()),
        )


# --------------------------------------------------------------------------- map_server maps


def _parse_scalar(text: str) -> Any:
    text = text.strip()
    if len(text) >= 2 and text[0] == text[-1] and text[0] in "'\"":
        return text[1:-1]
    if text.startswith("[") and text.endswith("]"):
        inner = text[1:-1].strip()
        return [_parse_scalar(p) for p in inner.split(",")] if inner else []
    if re.fullmatch(r"[+-]?\d+", text):
        return int(text)
    try:
        return float(text)
    except ValueError:
        pass
    lowered = text.lower()
    if lowered in ("true", "yes", "on"):
        return True
    if lowered in ("false", "no", "off"):
        return False
    return text


def parse_map_yaml(text: str, source: str = "map yaml") -> dict[str, Any]:
    """Parse the flat ``key: value`` YAML of a ``map_server`` map (no PyYAML needed).

    Supports comments, quoted strings, numbers, booleans and one-line flow lists
    (``origin: [-26.0, -11.0, 0.0]``), which is everything map_server files use.
    """
    out: dict[str, Any] = {}
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].rstrip() if "#" in raw else raw.rstrip()
        if not line.strip() or line.strip() == "---":
            continue
        if ":" not in line:
            raise WorldError(f"{source}:{lineno}: expected 'key: value', got {raw.strip()!r}")
        key, value = line.split(":", 1)
        out[key.strip()] = _parse_scalar(value)
    return out


def load_map_yaml(path: str | Path, *, unknown_occupied: bool = False) -> OccupancyGrid:
    """Read a ROS ``map_server`` map (YAML + PGM/PNG) into an :class:`OccupancyGrid`.

    As map_server does, a pixel value ``v`` (channels averaged) gives an occupancy
    probability ``p = (255 - v) / 255`` (``v / 255`` with ``negate: 1``); ``p >
    occupied_thresh`` is occupied, ``p < free_thresh`` free, anything between unknown.
    Unknown cells block rays and the car only when ``unknown_occupied`` is set (unknown
    space in a building map usually lies behind walls, and treating noisy grey pixels
    as walls would put phantom obstacles in the corridors). ``mode: scale``/``raw`` are
    read with the same thresholds. The origin's yaw is honoured.
    """
    from PIL import Image  # the sim extra; imported here so vector worlds need no Pillow

    path = Path(path)
    try:
        meta = parse_map_yaml(path.read_text(encoding="utf-8"), str(path))
    except OSError as exc:
        raise WorldError(f"{path}: cannot read map: {exc}") from exc
    for key in ("image", "resolution", "origin"):
        if key not in meta:
            raise WorldError(f"{path}: missing required key {key!r}")
    resolution = float(meta["resolution"])
    if not resolution > 0.0:
        raise WorldError(f"{path}: resolution must be > 0, got {resolution}")
    origin = meta["origin"]
    if not (isinstance(origin, list) and len(origin) == 3):
        raise WorldError(f"{path}: origin must be [x, y, yaw], got {origin!r}")
    ox, oy, oyaw = (float(v) for v in origin)
    occ_th = float(meta.get("occupied_thresh", 0.65))
    free_th = float(meta.get("free_thresh", 0.196))
    negate = bool(int(meta.get("negate", 0)))
    image_path = Path(str(meta["image"]))
    if not image_path.is_absolute():
        image_path = path.parent / image_path
    try:
        with Image.open(image_path) as im:
            if im.mode in ("L", "1", "P"):
                pixels = np.asarray(im.convert("L"), dtype=np.float64)
            elif im.mode.startswith("I"):
                arr = np.asarray(im, dtype=np.float64)
                pixels = arr * (255.0 / max(float(arr.max()), 1.0))
            else:
                # map_server averages the colour channels (and ignores alpha).
                pixels = np.asarray(im.convert("RGB"), dtype=np.float64).mean(axis=2)
    except OSError as exc:
        raise WorldError(f"{path}: cannot read image {image_path}: {exc}") from exc
    p = pixels / 255.0 if negate else (255.0 - pixels) / 255.0
    # Row 0 of the image is the top (largest y); the grid's row 0 is at the origin.
    p = p[::-1, :]
    occupied = p > occ_th
    free = p < free_th
    unknown = ~(occupied | free)
    blocking = occupied | unknown if unknown_occupied else occupied
    return OccupancyGrid(
        occupied=np.ascontiguousarray(blocking),
        resolution=resolution,
        origin=(ox, oy, oyaw),
        unknown=np.ascontiguousarray(unknown),
        source=str(path),
    )


# --------------------------------------------------------------------------- TOML worlds

_WORLD_KEYS = {
    "name",
    "description",
    "wall_height",
    "walls",
    "polylines",
    "map",
    "start",
    "recommended",
    "obstacles",
}
_OBSTACLE_KEYS = {"radius", "height", "x", "y", "path", "oscillate", "phase", "name"}


def _float_rows(value: Any, width: int, what: str) -> FloatArray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise WorldError(f"{what}: expected numbers, got {value!r}") from exc
    if arr.size == 0:
        return np.zeros((0, width), dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != width:
        raise WorldError(f"{what}: expected rows of {width} numbers, got shape {arr.shape}")
    return arr


def polyline_segments(points: FloatArray) -> FloatArray:
    """The (N-1, 4) segments joining consecutive points of an (N, 2) polyline."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    return np.hstack([pts[:-1], pts[1:]])


def _parse_obstacle(raw: Mapping[str, Any], where: str) -> Obstacle:
    unknown = set(raw) - _OBSTACLE_KEYS
    if unknown:
        raise WorldError(
            f"{where}: unknown key(s) {sorted(unknown)}; allowed: {sorted(_OBSTACLE_KEYS)}"
        )
    if "radius" not in raw:
        raise WorldError(f"{where}: 'radius' is required")
    path = [tuple(r) for r in _float_rows(raw.get("path", []), 3, f"{where}.path").tolist()]
    osc = raw.get("oscillate")
    oscillate: tuple[float, float, float] | None = None
    if osc is not None:
        if not (isinstance(osc, list) and len(osc) == 3):
            raise WorldError(f"{where}.oscillate: expected [amplitude, period, axis_rad]")
        oscillate = (float(osc[0]), float(osc[1]), float(osc[2]))
    try:
        return Obstacle(
            radius=float(raw["radius"]),
            height=float(raw.get("height", 1.7)),
            x=float(raw.get("x", 0.0)),
            y=float(raw.get("y", 0.0)),
            path=path,
            oscillate=oscillate,
            phase=float(raw.get("phase", 0.0)),
            name=str(raw.get("name", "")),
        )
    except ValueError as exc:
        raise WorldError(f"{where}: {exc}") from exc


def parse_world(data: Mapping[str, Any], source: str = "world", base: Path | None = None) -> World:
    """Build a :class:`World` from a parsed TOML world table (see the module docstring)."""
    unknown = set(data) - _WORLD_KEYS
    if unknown:
        raise WorldError(
            f"{source}: unknown key(s) {sorted(unknown)}; allowed: {sorted(_WORLD_KEYS)}"
        )
    parts = [_float_rows(data.get("walls", []), 4, f"{source}: walls")]
    for i, line in enumerate(data.get("polylines", [])):
        pts = _float_rows(line, 2, f"{source}: polylines[{i}]")
        if pts.shape[0] < 2:
            raise WorldError(f"{source}: polylines[{i}] needs at least 2 points")
        parts.append(polyline_segments(pts))
    segments = np.vstack(parts)
    grid = None
    if "map" in data:
        map_path = Path(str(data["map"]))
        if not map_path.is_absolute() and base is not None:
            map_path = base / map_path
        grid = load_map_yaml(map_path)
    start_raw = data.get("start", {})
    bad = set(start_raw) - {"x", "y", "yaw"}
    if bad:
        raise WorldError(f"{source}: unknown key(s) {sorted(bad)} in [start]; allowed: x, y, yaw")
    start = Pose2D(
        float(start_raw.get("x", 0.0)),
        float(start_raw.get("y", 0.0)),
        float(start_raw.get("yaw", 0.0)),
    )
    obstacles = tuple(
        _parse_obstacle(o, f"{source}: obstacles[{i}]")
        for i, o in enumerate(data.get("obstacles", []))
    )
    if segments.shape[0] == 0 and grid is None:
        raise WorldError(f"{source}: a world needs walls, polylines or a map")
    return World(
        name=str(data.get("name", Path(source).stem)),
        segments=segments,
        grid=grid,
        wall_height=float(data.get("wall_height", DEFAULT_WALL_HEIGHT)),
        obstacles=obstacles,
        start=start,
        description=str(data.get("description", "")),
        recommended=dict(data.get("recommended", {})),
        source=source,
    )


def builtin_worlds() -> list[str]:
    """The names of the worlds shipped in the package (``drivers/sim/worlds/*.toml``)."""
    folder = resources.files("drivers.sim").joinpath("worlds")
    return sorted(p.name[: -len(".toml")] for p in folder.iterdir() if p.name.endswith(".toml"))


def load_world(name_or_path: str | Path, *, wall_height: float | None = None) -> World:
    """Load a built-in world by name, a TOML world file, or a ``map_server`` YAML map.

    A ``.yaml``/``.yml`` path gives a grid-only world named after the file, starting at
    the map frame's origin. ``wall_height`` (m) overrides the file's value.
    """
    text = str(name_or_path)
    path = Path(text)
    if path.suffix.lower() in (".yaml", ".yml"):
        grid = load_map_yaml(path)
        world = World(name=path.stem, grid=grid, source=str(path))
    elif path.suffix.lower() == ".toml" or path.exists():
        try:
            data = tomllib.loads(path.read_text(encoding="utf-8"))
        except OSError as exc:
            raise WorldError(f"{path}: cannot read world: {exc}") from exc
        except tomllib.TOMLDecodeError as exc:
            raise WorldError(f"{path}: invalid TOML: {exc}") from exc
        world = parse_world(data, str(path), base=path.parent)
    else:
        names = builtin_worlds()
        if text not in names:
            raise WorldError(
                f"unknown world {text!r}: not a file; built-in worlds are {', '.join(names)}"
            )
        res = resources.files("drivers.sim").joinpath("worlds").joinpath(f"{text}.toml")
        data = tomllib.loads(res.read_text(encoding="utf-8"))
        world = parse_world(data, f"builtin:{text}")
    if wall_height is not None:
        world = dataclasses.replace(world, wall_height=float(wall_height))
    return world
