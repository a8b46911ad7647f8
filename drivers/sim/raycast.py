"""3-D ray casting against the simulated world: walls of finite height, the floor, obstacles.

A ray leaves the sensor at ``origin = (x, y, z)`` (z = height above the floor, m) with a
horizontal direction ``yaw`` (rad, world frame, counter-clockwise from x) and an
``elevation`` φ (rad, up positive). Along the horizontal distance t its height is
``z + t·tan φ``. It can hit:

- a wall (height ``H = world.wall_height``) at horizontal distance t when
  ``0 <= z + t·tan φ <= H``: the set of such t is an interval, the ray's *window*, so a
  ray that rises above the walls passes over every wall beyond, and a ray from a sensor
  above the walls can only hit a wall once it has descended below ``H``;
- the floor, for a downward ray, at ``t = z / tan(-φ)``;
- an obstacle (a vertical cylinder of radius r and height h_o): its side where the
  entry point is inside the obstacle's window, or its top when a downward ray descends
  into it.

The nearest hit wins, and the result is the 3-D range ``t / cos φ``; ``inf`` means no
return within ``max_range``.

Methods:

- **Vector walls**: exact ray/segment intersection, vectorised over rays × segments.
  With many segments and many rays a coarse angular cull bins the rays into
  ``sector_count`` sectors around the origin and intersects each sector's rays only with
  the segments that subtend that sector and are near enough for the sector's longest
  window.
- **Occupancy grids**: sphere tracing on the Euclidean distance transform of the free
  space (``scipy.ndimage.distance_transform_edt``), clipped to the grid and to the ray's
  window, then refined by bisection between the last free and the first occupied
  sample. Accuracy is a fraction of a cell; a grazing ray may clip the corner of a cell
  by up to half a cell.

Fans (:meth:`RayCaster.cast_fans`): N horizontal directions × R elevations from one
origin, the shape of a spinning LIDAR's firing sequences (the VLP-16's 16 lasers fire
2.304 µs apart, 0.124° from first to last at 600 RPM; ``drivers.sim.lidar_model`` casts
a sequence at its mean azimuth). When the sensor is within the walls' height
(``0 <= z <= H``, which makes every window start at the sensor), the walls need only
one 2-D cast per direction, because every wall has the same height:

- vector walls: the nearest segment crossing at horizontal distance ``t_w`` (any
  ``t >= 0`` up to the longest window). A ray whose window ends before ``t_w`` (it
  has passed over the wall, or hit the floor) cannot hit any farther wall either, as
  its window is one interval starting at 0; so ring j hits the wall iff
  ``t_w <= hi_j`` - exactly the general path's answer;
- grids: one sphere trace per direction to the longest window. Its samples do not
  depend on where the window ends, so ring j's answer is the trace's hit iff the
  trace's first occupied sample is ``<=`` ring j's window end (the general path's
  stopping test), with the same bisection;
- the floor is per elevation, and obstacles (few) are intersected exactly per ray
  from the 2-D circle crossings and each elevation's window on each obstacle.

So a fan costs N 2-D rays plus O(N·R·(1 + obstacles)) elementwise work instead of
N·R full rays; its results equal :meth:`cast` of the same rays (a property test checks
this to 1e-9 m). A sensor above the walls falls back to :meth:`cast`.

Cost: one call does all its rays at once, so per-call overhead is a few dozen numpy
operations (tens of microseconds). The simulated VLP-16 casts the fans of one packet
(24 sequences × 16 lasers) or of a group of packets per call, at the packet's (group's)
pose and obstacle positions; see ``drivers.sim.lidar_model``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from drivers.sim.obstacles import obstacle_arrays
from drivers.sim.world import World

FloatArray = npt.NDArray[np.float64]
ArrayLike = npt.ArrayLike

_TWO_PI = 2.0 * math.pi


def ray_windows(
    z: float, tan_phi: FloatArray, height: float | FloatArray
) -> tuple[FloatArray, FloatArray]:
    """The horizontal-distance interval [lo, hi] where a ray's height is within [0, height].

    ``z`` is the ray's start height; ``tan_phi`` (N,) the tangent of each ray's elevation.
    An empty window has ``lo > hi`` (``lo = inf``). ``height`` broadcasts against
    ``tan_phi`` (per obstacle heights use shape (1, K) against (N, 1)).
    """
    k = np.asarray(tan_phi, dtype=np.float64)
    h = np.asarray(height, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        a = (0.0 - z) / k
        b = (h - z) / k
    lo = np.maximum(0.0, np.minimum(a, b))
    hi = np.maximum(a, b)
    flat = k == 0.0
    if np.any(flat):
        inside = (z >= 0.0) & (z <= h)
        flat_lo = np.where(inside, 0.0, np.inf)
        flat_hi = np.where(inside, np.inf, -np.inf)
        lo = np.where(flat, flat_lo, lo)
        hi = np.where(flat, flat_hi, hi)
    return lo, hi


class RayCaster:
    """Casts rays against one :class:`~drivers.sim.world.World` (walls, grid, obstacles).

    ``max_range`` is the sensor's 3-D maximum range (m; VLP-16: 100). The grid's
    distance transform is computed once here. ``sector_count`` and ``cull_threshold``
    tune the angular cull for vector walls: it is used when ``rays × segments`` exceeds
    ``cull_threshold`` and there are more than 32 segments (below that a single
    vectorised block is faster than the cull's bookkeeping).
    """

    def __init__(
        self,
        world: World,
        *,
        max_range: float = 100.0,
        sector_count: int = 64,
        cull_threshold: int = 200_000,
        max_grid_iterations: int = 400,
    ) -> None:
        if not max_range > 0.0:
            raise ValueError(f"max_range must be > 0 m, got {max_range}")
        self.world = world
        self.max_range = float(max_range)
        self.sector_count = int(sector_count)
        self.cull_threshold = int(cull_threshold)
        self.max_grid_iterations = int(max_grid_iterations)
        seg = world.segments
        self._px = np.ascontiguousarray(seg[:, 0])
        self._py = np.ascontiguousarray(seg[:, 1])
        self._ex = np.ascontiguousarray(seg[:, 2] - seg[:, 0])
        self._ey = np.ascontiguousarray(seg[:, 3] - seg[:, 1])
        self._grid = world.grid
        self._fan_key: tuple[float, bytes] | None = None
        self._fan_cache: (
            tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray] | None
        ) = None
        self._dist_flat: npt.NDArray[np.float32] | None = None
        if world.grid is not None and bool(world.grid.occupied.any()):
            from scipy.ndimage import distance_transform_edt  # the sim extra

            # Distance (m) from each free cell's centre to the nearest occupied cell's
            # centre; occupied cells are 0, which doubles as the hit test.
            dist = distance_transform_edt(~world.grid.occupied) * world.grid.resolution
            self._dist_flat = np.ascontiguousarray(dist, dtype=np.float32).ravel()

    # ------------------------------------------------------------------ public API

    def cast(
        self,
        origin: Sequence[float],
        yaw: ArrayLike,
        elevation: ArrayLike = 0.0,
        t: float = 0.0,
        *,
        obstacles: bool = True,
    ) -> FloatArray:
        """3-D ranges (m) of rays from ``origin`` (x, y, z); ``inf`` where nothing is hit.

        ``yaw`` (N,) are horizontal directions (rad, world frame), ``elevation`` (N,) or a
        scalar (rad, up positive). ``t`` (s) is the sim time at which the obstacles'
        positions are taken. ``z`` must be >= 0 (the floor is z = 0).
        """
        ox, oy, oz = (float(v) for v in origin)
        if oz < 0.0:
            raise ValueError(f"sensor height must be >= 0 m (the floor), got {oz}")
        yaw_a = np.asarray(yaw, dtype=np.float64).ravel()
        elev = np.broadcast_to(np.asarray(elevation, dtype=np.float64), yaw_a.shape)
        ux = np.cos(yaw_a)
        uy = np.sin(yaw_a)
        tan_phi = np.tan(elev)
        cos_phi = np.cos(elev)
        t_max = self.max_range * cos_phi  # horizontal distance at the 3-D max range

        lo, hi = ray_windows(oz, tan_phi, self.world.wall_height)
        hi = np.minimum(hi, t_max)
        # The floor, for the downward rays (hi already stops at it when it is nearer).
        with np.errstate(divide="ignore", invalid="ignore"):  # 0/0 for a level ray at z = 0
            floor_t = np.where(tan_phi < 0.0, oz / -tan_phi, np.inf)
        best = np.where(floor_t <= t_max, floor_t, np.inf)

        if self._px.size:
            best = np.minimum(best, self._segment_hits(ox, oy, yaw_a, ux, uy, lo, hi))
        if self._dist_flat is not None:
            best = np.minimum(best, self._grid_hits(ox, oy, ux, uy, lo, np.minimum(hi, best)))
        if obstacles and self.world.obstacles:
            best = np.minimum(best, self._obstacle_hits(ox, oy, oz, ux, uy, tan_phi, t_max, t))
        return best / cos_phi

    def cast_horizontal(
        self, origin: Sequence[float], yaw: ArrayLike, t: float = 0.0
    ) -> FloatArray:
        """Ranges of level rays (elevation 0) from ``origin`` (x, y, z)."""
        return self.cast(origin, yaw, 0.0, t)

    def cast_fans(
        self,
        origin: Sequence[float],
        yaw: ArrayLike,
        elevation: ArrayLike,
        t: float = 0.0,
        *,
        obstacles: bool = True,
    ) -> FloatArray:
        """3-D ranges (N, R) of N vertical fans of rays from ``origin`` (x, y, z).

        Ray ``(i, j)`` has horizontal direction ``yaw[i]`` (rad, world frame) and
        elevation ``elevation[j]`` (rad, up positive); ``inf`` where nothing is hit.
        The result equals ``cast(origin, repeat(yaw, R), tile(elevation, N), t)``
        reshaped to (N, R), but the walls cost one 2-D ray per fan (see the module
        docstring). ``t`` (s) is the sim time of the obstacles' positions.
        """
        ox, oy, oz = (float(v) for v in origin)
        if oz < 0.0:
            raise ValueError(f"sensor height must be >= 0 m (the floor), got {oz}")
        yaw_a = np.asarray(yaw, dtype=np.float64).ravel()
        elev = np.asarray(elevation, dtype=np.float64).ravel()
        n, r = yaw_a.size, elev.size
        rings = self._fan_rings(oz, elev)
        if rings is None:
            # The sensor is above the walls: a window may start beyond a nearer wall,
            # so the nearest 2-D crossing does not decide; take the general path.
            ranges = self.cast(
                origin, np.repeat(yaw_a, r), np.tile(elev, n), t, obstacles=obstacles
            )
            return ranges.reshape(n, r)
        tan_phi, cos_phi, t_max, hi, floor_hit = rings
        best = np.broadcast_to(floor_hit, (n, r))
        ux = np.cos(yaw_a)
        uy = np.sin(yaw_a)
        zero = np.zeros(n)
        if self._px.size:
            # Nearest crossing within the longest window; ring j sees it iff within its own.
            reach = float(np.max(hi, initial=0.0))
            t_w = self._segment_hits(ox, oy, yaw_a, ux, uy, zero, np.full(n, reach))
            best = np.minimum(best, np.where(t_w[:, None] <= hi[None, :], t_w[:, None], np.inf))
        if self._dist_flat is not None:
            end = np.minimum(hi[None, :], best)  # each ray's window end, as cast() passes it
            reach = float(np.max(end, initial=0.0))
            sample, value = self._grid_trace(ox, oy, ux, uy, zero, np.full(n, reach))
            grid_t = np.where(sample[:, None] <= end, value[:, None], np.inf)
            best = np.minimum(best, grid_t)
        if obstacles and self.world.obstacles:
            best = np.minimum(best, self._obstacle_fan_hits(ox, oy, oz, ux, uy, tan_phi, t_max, t))
        out: FloatArray = best / cos_phi[None, :]
        return out

    def _fan_rings(
        self, oz: float, elev: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray] | None:
        """Per elevation: tan, cos, the horizontal max range, the wall window's end and
        the floor hit (``inf``: none), as :meth:`cast` computes them; ``None`` when a
        window does not start at the sensor. Cached for the last (height, elevations):
        a spinning sensor asks for the same ones every time."""
        key = (oz, elev.tobytes())
        if self._fan_key == key:
            return self._fan_cache
        tan_phi = np.tan(elev)
        cos_phi = np.cos(elev)
        t_max = self.max_range * cos_phi
        lo, hi = ray_windows(oz, tan_phi, self.world.wall_height)
        out: tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray] | None = None
        if np.all(lo == 0.0):
            with np.errstate(divide="ignore", invalid="ignore"):
                floor_t = np.where(tan_phi < 0.0, oz / -tan_phi, np.inf)
            floor_hit = np.where(floor_t <= t_max, floor_t, np.inf)
            out = (tan_phi, cos_phi, t_max, np.minimum(hi, t_max), floor_hit)
        self._fan_key = key
        self._fan_cache = out
        return out

    # ------------------------------------------------------------------ vector walls

    def _segment_hits(
        self,
        ox: float,
        oy: float,
        yaw: FloatArray,
        ux: FloatArray,
        uy: FloatArray,
        lo: FloatArray,
        hi: FloatArray,
    ) -> FloatArray:
        n = yaw.size
        m = self._px.size
        if m <= 32 or n * m <= self.cull_threshold:
            return self._segment_block(ox, oy, ux, uy, lo, hi, slice(None))
        return self._segment_culled(ox, oy, yaw, ux, uy, lo, hi)

    def _segment_block(
        self,
        ox: float,
        oy: float,
        ux: FloatArray,
        uy: FloatArray,
        lo: FloatArray,
        hi: FloatArray,
        segs: slice | npt.NDArray[np.intp],
    ) -> FloatArray:
        """Nearest hit of each ray on the given segments, within its window (exact)."""
        qx = self._px[segs] - ox
        qy = self._py[segs] - oy
        ex = self._ex[segs]
        ey = self._ey[segs]
        # Ray o + t·u, segment p + s·e: t = (q × e) / (u × e), s = (q × u) / (u × e).
        # Layout (segments, rays), reduced over the leading axis: numpy reduces a short
        # trailing axis row by row, which costs more than the arithmetic here.
        if qx.size == 0:
            return np.full(ux.shape, np.inf)
        denom = ux[None, :] * ey[:, None] - uy[None, :] * ex[:, None]
        num_t = qx * ey - qy * ex
        num_s = qx[:, None] * uy[None, :] - qy[:, None] * ux[None, :]
        with np.errstate(divide="ignore", invalid="ignore"):
            tt = num_t[:, None] / denom
            ss = num_s / denom
        ok = (ss >= 0.0) & (ss <= 1.0) & (tt >= lo[None, :]) & (tt <= hi[None, :])
        out: FloatArray = np.where(ok, tt, np.inf).min(axis=0)
        return out

    def _segment_culled(
        self,
        ox: float,
        oy: float,
        yaw: FloatArray,
        ux: FloatArray,
        uy: FloatArray,
        lo: FloatArray,
        hi: FloatArray,
    ) -> FloatArray:
        """Angular-sector cull: each sector's rays against the segments that can reach it."""
        k_sec = self.sector_count
        width = _TWO_PI / k_sec
        ax = self._px - ox
        ay = self._py - oy
        bx = ax + self._ex
        by = ay + self._ey
        a0 = np.mod(np.arctan2(ay, ax), _TWO_PI)
        a1 = np.mod(np.arctan2(by, bx), _TWO_PI)
        span = np.mod(a1 - a0, _TWO_PI)
        # A segment subtends the shorter arc between its end points (< pi unless the origin
        # is on its line, where the whole half-plane is kept to stay conservative).
        start = np.where(span <= math.pi, a0, a1)
        arc = np.where(span <= math.pi, span, _TWO_PI - span)
        arc = np.where(arc >= math.pi - 1e-9, math.pi, arc)
        b0 = np.floor(start / width).astype(np.int64)
        nb = np.floor((start + arc) / width).astype(np.int64) - b0 + 1
        # Distance from the origin to each segment, for the range cull.
        e2 = self._ex**2 + self._ey**2
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.clip(-(ax * self._ex + ay * self._ey) / e2, 0.0, 1.0)
        s = np.where(e2 > 0.0, s, 0.0)
        dmin = np.hypot(ax + s * self._ex, ay + s * self._ey)
        sectors = np.arange(k_sec)[:, None]
        cover = np.mod(sectors - b0[None, :], k_sec) < nb[None, :]  # (K, M)

        ray_sector = np.minimum(np.floor(np.mod(yaw, _TWO_PI) / width).astype(np.int64), k_sec - 1)
        out = np.full(yaw.shape, np.inf)
        order = np.argsort(ray_sector, kind="stable")
        sorted_sec = ray_sector[order]
        bounds = np.flatnonzero(np.diff(sorted_sec)) + 1
        for chunk in np.split(order, bounds):
            if chunk.size == 0:
                continue
            sec = int(ray_sector[chunk[0]])
            reach = float(np.max(np.where(lo[chunk] <= hi[chunk], hi[chunk], 0.0)))
            segs = np.flatnonzero(cover[sec] & (dmin <= reach))
            if segs.size == 0:
                continue
            out[chunk] = self._segment_block(
                ox, oy, ux[chunk], uy[chunk], lo[chunk], hi[chunk], segs
            )
        return out

    # ------------------------------------------------------------------ occupancy grid

    def _grid_hits(
        self,
        ox: float,
        oy: float,
        ux: FloatArray,
        uy: FloatArray,
        lo: FloatArray,
        hi: FloatArray,
    ) -> FloatArray:
        """Sphere tracing on the distance transform, within each ray's window."""
        return self._grid_trace(ox, oy, ux, uy, lo, hi)[1]

    def _grid_trace(
        self,
        ox: float,
        oy: float,
        ux: FloatArray,
        uy: FloatArray,
        lo: FloatArray,
        hi: FloatArray,
    ) -> tuple[FloatArray, FloatArray]:
        """Sphere tracing: (the first occupied sample, the refined hit), ``inf`` if none.

        The samples of a ray depend only on its start (``lo``, the grid entry), not on
        its window end: a shorter window ending at ``e`` has the same hit iff the first
        occupied sample is ``<= e`` (what :meth:`cast_fans` relies on).
        """
        grid = self._grid
        dist = self._dist_flat
        assert grid is not None and dist is not None
        res = grid.resolution
        ny, nx = grid.shape
        oyaw = grid.origin[2]
        c, s = math.cos(oyaw), math.sin(oyaw)
        g0x, g0y = (float(v) for v in grid.world_to_grid(ox, oy))
        # Direction in grid cells per metre of horizontal travel.
        dgx = (c * ux + s * uy) / res
        dgy = (-s * ux + c * uy) / res
        # Slab clip against the grid box [0, nx] x [0, ny]; an axis-parallel ray divides by
        # a tiny number instead of zero, which gives the right (huge) slab bounds.
        sx = np.where(dgx == 0.0, 1e-300, dgx)
        sy = np.where(dgy == 0.0, 1e-300, dgy)
        tx1 = (0.0 - g0x) / sx
        tx2 = (nx - g0x) / sx
        ty1 = (0.0 - g0y) / sy
        ty2 = (ny - g0y) / sy
        t_enter = np.maximum(np.minimum(tx1, tx2), np.minimum(ty1, ty2))
        t_exit = np.minimum(np.maximum(tx1, tx2), np.maximum(ty1, ty2))

        t0 = np.maximum(lo, t_enter)
        t_end = np.minimum(hi, t_exit - 1e-9 * res)
        out = np.full(ux.shape, np.inf)
        live = np.flatnonzero(t0 <= t_end)
        # The working set as one (6, n) array, so dropping finished rays is one gather:
        # rows = t, previous t, cells/m in x, cells/m in y, window end, ray index.
        work = np.stack(
            [t0[live], t0[live], dgx[live], dgy[live], t_end[live], live.astype(np.float64)]
        )
        # Safe step: D - sqrt(2)·res bounds the distance from any point of the current cell
        # to any occupied cell; the floor of half a cell keeps grazing rays moving.
        slack = math.sqrt(2.0) * res
        min_step = 0.5 * res
        hit_rows: list[FloatArray] = []
        for _ in range(self.max_grid_iterations):
            if work.shape[1] == 0:
                break
            tt = work[0]
            cell = (g0y + tt * work[3]).astype(np.intp) * nx + (g0x + tt * work[2]).astype(np.intp)
            d = dist[cell]
            hit = d == 0.0
            if hit.any():
                hit_rows.append(work[:, hit])
            step = np.maximum(d - slack, min_step)
            work[1] = tt
            tt += step
            work = work[:, (tt <= work[4]) & ~hit]
        sample = np.full(ux.shape, np.inf)
        if not hit_rows:
            return sample, out
        found = np.concatenate(hit_rows, axis=1)
        hits = found[5].astype(np.intp)
        # Bisect between the last free sample and the first occupied one.
        a = found[1]
        b = found[0]
        first = a >= b  # occupied at the very first sample (window start or grid entry)
        hdgx = found[2]
        hdgy = found[3]
        for _ in range(6):
            mid = 0.5 * (a + b)
            cell = (g0y + mid * hdgy).astype(np.intp) * nx + (g0x + mid * hdgx).astype(np.intp)
            occ = dist[cell] == 0.0
            b = np.where(occ, mid, b)
            a = np.where(occ, a, mid)
        out[hits] = np.where(first, found[0], b)
        sample[hits] = found[0]
        return sample, out

    # ------------------------------------------------------------------ obstacles

    def _circle_crossings(
        self, ox: float, oy: float, ux: FloatArray, uy: FloatArray, t: float
    ) -> tuple[FloatArray, FloatArray, FloatArray, npt.NDArray[np.bool_]]:
        """Horizontal crossings of the rays (N) with the obstacles' circles (K) at time ``t``.

        Returns the obstacles' heights (K,), the entry and exit distances (N, K) and
        which rays cross a circle ahead from outside it (N, K).
        """
        centres, radii, heights = obstacle_arrays(self.world.obstacles, t)
        qx = ox - centres[:, 0]
        qy = oy - centres[:, 1]
        cq = qx * qx + qy * qy - radii * radii  # > 0: the sensor is outside the obstacle
        b = ux[:, None] * qx[None, :] + uy[:, None] * qy[None, :]
        disc = b * b - cq[None, :]
        with np.errstate(invalid="ignore"):
            root = np.sqrt(np.maximum(disc, 0.0))
        t_in = -b - root
        t_out = -b + root
        crosses = (disc >= 0.0) & (cq[None, :] > 0.0) & (t_out > 0.0)
        return heights, t_in, t_out, crosses

    def _obstacle_hits(
        self,
        ox: float,
        oy: float,
        oz: float,
        ux: FloatArray,
        uy: FloatArray,
        tan_phi: FloatArray,
        t_max: FloatArray,
        t: float,
    ) -> FloatArray:
        """Nearest hit on the obstacles' sides or tops (exact), vectorised rays × obstacles."""
        heights, t_in, t_out, crosses = self._circle_crossings(ox, oy, ux, uy, t)
        lo, hi = ray_windows(oz, tan_phi[:, None], heights[None, :])
        hi = np.minimum(hi, t_max[:, None])
        cand = np.maximum(t_in, lo)
        ok = crosses & (cand <= np.minimum(t_out, hi))
        out: FloatArray = np.where(ok, cand, np.inf).min(axis=1)
        return out

    def _obstacle_fan_hits(
        self,
        ox: float,
        oy: float,
        oz: float,
        ux: FloatArray,
        uy: FloatArray,
        tan_phi: FloatArray,
        t_max: FloatArray,
        t: float,
    ) -> FloatArray:
        """:meth:`_obstacle_hits` for fans: (N, R), from (N, K) crossings and (R, K) windows."""
        heights, t_in, t_out, crosses = self._circle_crossings(ox, oy, ux, uy, t)
        lo, hi = ray_windows(oz, tan_phi[None, :], heights[:, None])  # (K, R)
        hi = np.minimum(hi, t_max[None, :])
        # (K, N, R), reduced over the leading axis: numpy's reductions over a short
        # trailing axis cost far more than elementwise minima of whole planes.
        t_in_k = t_in.T[:, :, None]
        t_out_k = t_out.T[:, :, None]
        cand = np.maximum(t_in_k, lo[:, None, :])
        ok = crosses.T[:, :, None] & (cand <= np.minimum(t_out_k, hi[:, None, :]))
        out: FloatArray = np.where(ok, cand, np.inf).min(axis=0)
        return out
