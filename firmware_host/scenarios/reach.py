"""Whether a scenario's goal can be reached from its start at all.

A goal placed on the wrong side of a wall (behind the followed wall, say) makes a case
whose failure reads as the follower's: the car passes at the circle's rim or misses it.
The goal's centre must be a place the car can be. This check rasterises the world's
walls, keeps the cells where the car fits (at least ``clearance`` from every wall), and
asks whether the start's connected region of those cells holds the goal's centre. It is
a necessary condition only: it ignores obstacles, the car's turning radius and its
heading, so it never rejects a goal a car could reach. Unknown map cells count as free
for the same reason.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from drivers.sim.vehicle import VehicleParams
from drivers.sim.world import Pose2D, World
from firmware_host.scenarios.schema import Scenario
from firmware_host.scenarios.setup import start_pose

BoolArray = npt.NDArray[np.bool_]

RESOLUTION = 0.05
"""m; the cell size of the free-space raster."""


def _walls_raster(world: World, resolution: float) -> tuple[BoolArray, float, float]:
    """Occupied cells of the world's walls (segments and grid) and the raster's origin."""
    xmin, ymin, xmax, ymax = world.bounds()
    pad = 4 * resolution
    x0, y0 = xmin - pad, ymin - pad
    nx = math.ceil((xmax - xmin + 2 * pad) / resolution) + 1
    ny = math.ceil((ymax - ymin + 2 * pad) / resolution) + 1
    occ = np.zeros((ny, nx), dtype=np.bool_)
    for sx0, sy0, sx1, sy1 in world.segments:
        # Samples every half cell mark every cell the segment crosses.
        n = math.ceil(math.hypot(sx1 - sx0, sy1 - sy0) / (0.5 * resolution)) + 1
        t = np.linspace(0.0, 1.0, n)
        ix = np.floor((sx0 + t * (sx1 - sx0) - x0) / resolution).astype(np.int64)
        iy = np.floor((sy0 + t * (sy1 - sy0) - y0) / resolution).astype(np.int64)
        occ[iy, ix] = True
    if world.grid is not None:
        cx = x0 + (np.arange(nx) + 0.5) * resolution
        cy = y0 + (np.arange(ny) + 0.5) * resolution
        gx, gy = np.meshgrid(cx, cy)
        occ |= world.grid.is_occupied(gx, gy)
    return occ, x0, y0


def reachable(world: World, start: Pose2D, point: tuple[float, float], clearance: float) -> bool:
    """Whether free space at least ``clearance`` from the walls joins ``start`` to ``point``.

    A start that is itself closer than ``clearance`` to a wall is judged from the nearest
    cell that is not.
    """
    from scipy import ndimage  # the sim extra, which every scenario run needs

    occ, x0, y0 = _walls_raster(world, RESOLUTION)
    free = ndimage.distance_transform_edt(~occ) * RESOLUTION >= clearance
    labels, _ = ndimage.label(free)
    ny, nx = occ.shape
    cx = x0 + (np.arange(nx) + 0.5) * RESOLUTION
    cy = y0 + (np.arange(ny) + 0.5) * RESOLUTION
    gx, gy = np.meshgrid(cx, cy)
    near_start = np.hypot(gx - start.x, gy - start.y)
    near_start[~free] = np.inf
    if not np.isfinite(near_start).any():
        return False
    iy, ix = np.unravel_index(int(np.argmin(near_start)), near_start.shape)
    region = labels == labels[iy, ix]
    px = math.floor((point[0] - x0) / RESOLUTION)
    py = math.floor((point[1] - y0) / RESOLUTION)
    return 0 <= px < nx and 0 <= py < ny and bool(region[py, px])


def unreachable_goal(scenario: Scenario, world: World) -> str | None:
    """Why the scenario's goal cannot be reached from its start, or None when it can.

    The clearance is half the simulated car's width less one cell, so the raster's own
    coarseness never closes a passage the car fits through.
    """
    g = scenario.goal
    if g is None:
        return None
    clearance = 0.5 * VehicleParams().width - RESOLUTION
    start = start_pose(scenario, world)
    if reachable(world, start, (g.x, g.y), clearance):
        return None
    return (
        f"goal: its centre ({g.x:g}, {g.y:g}) is not reachable from the start "
        f"({start.x:g}, {start.y:g}): no free space {clearance:g} m clear of the walls joins "
        "them (is the goal behind a wall?)"
    )


__all__ = ["RESOLUTION", "reachable", "unreachable_goal"]
