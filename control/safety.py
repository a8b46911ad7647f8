"""The safety controller: the footprint swept along the car's path, a speed limit, a stop.

Per cone scan (``SafetyController.update``):

1. **Trust.** No scan, a scan older than ``stale_age``, a scan closed by a timeout
   (``complete`` False) or no finite speed is STOP. ``check_stale(now)`` applies the age
   rule from a watchdog when no scan arrives at all.
2. **The path.** The car will follow the arc of the steering navigation commands,
   reached from the servo's present angle at ``steering_rate`` and bounded by
   ``max_steering``, with curvature ``tan(delta) / wheelbase`` (the kinematic bicycle,
   robot origin on the rear axle). ``path_poses`` samples that path every ``path_step``
   over the horizon the planned speed needs. The footprint is the car's rectangle, from
   ``rear_offset`` behind the origin to the bumper (``lidar_x + front_offset``), and
   ``half_width + corridor_margin`` to each side: its sides sweep too.
3. **Free length.** ``first_contact`` gives, for every point in the cone (``cone_deg``
   wide), the distance the car travels along the path before its footprint reaches the
   point (``inf`` off the path). A bin that no packet covered (``scan.covered``) is not
   free space: it holds what the scan before saw there (``fill_holes``), and where that
   scan did not cover it either, its whole ray counts as an obstacle. Bins with no return
   are free.
4. **Followed wall.** The report's filter (eq. 2.3): points within ``wall_tolerance`` of
   the follower's fitted line (fresh, tight and nearly parallel to the heading, see
   ``wall_line_usable``) do not limit the speed, so a correction toward the wall does not
   slow the car. They are never dropped within the stop distance: a wall point the path
   reaches that soon stops the car like any other.
5. **Verdict.** With ``v`` the car's speed now (``max(measured, sent)``):

   - STOP (``obstacle``) when the free length is below ``stop_distance(v)``
     ``= v^2 / (2 brake_decel) + v latency + margin``, or (``ttc``) when the time to
     reach the point along the path, ``free / v``, is below ``ttc_threshold``;
   - a speed cap otherwise: the highest speed whose ``cap_distance`` (at ``cap_decel``,
     with the drive's ``response_time`` on top of the latency) fits the free length.
     ``cap_decel`` is below ``brake_decel`` and the limiter's deceleration, so a car
     slowing along the cap stays outside its stop distance;
   - STOP (``no_path``) when the cap is below ``creep_speed``: not even a creep fits;
   - CAPPED when the cap is below the speed navigation plans; DRIVE (``clear``) else.

6. **Hysteresis.** STOP -> DRIVE/CAPPED once every scan for the hold time (scan stamps)
   has been clear; DRIVE -> STOP at once. The hold is ``hold_time``, doubled (up to
   ``hold_max``) each time an obstacle stops the car again within ``restop_window`` of a
   release (something that moves in and out of the path); driving clear for
   ``restop_window`` brings it back. The controller starts in STOP (no scan yet); its
   first fresh, clear scan releases it at once, since nothing was seen that could
   flicker, but every later STOP (an obstacle, stale or incomplete data) waits the hold.

A car stopped in front of something it can steer away from resumes on its own: while it
stands, the path is judged at navigation's present steering, so once the follower's
steering gives a free path the car creeps along it at the capped speed. A car boxed in
stays in STOP with reason ``no_path``; teleop, above safety, can back it out. Safety never
reverses.

Things that may move: a free-standing compact object (at most ``COMPACT_SIZE`` across,
not a wall: neither a straight piece on one line with its neighbours, which a gap in the
returns cut from a wall, nor anything made of or bounded by bins ``fill_holes`` held from
the scan before, which still count as obstacles but are no evidence of an object) that was
on the path (judged ``moving_lead`` m past the cap's horizon), and
points that appeared while the car stood where a scan a moment before saw free space,
are movers. Points ahead within ``moving_margin`` of a mover are judged on a footprint
widened by ``moving_margin`` on each side, so a person who stepped out of the path, or
swings in and out beside it, is judged by where they may reach, not where they happen
to be when the hold ends. A mover is forgotten ``moving_memory`` s after it was last on
that widened path or seen moving: the car passes people wide or waits for them (teleop
can take it past), and a wall, which is never a mover, never holds it so.

Blind zone: the LIDAR sees nothing nearer than ``scan.range_min``; when a point within
``blind_band`` of it stopped the car, leaving STOP also needs ``blind_min_returns``
returns on the path (the beams see past where the obstacle was).

Pure: geometry in the robot frame (x forward, y left, origin at the rear axle), time as
an argument, no clock reads.
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from dataclasses import dataclass, field
from enum import Enum

import numpy as np
import numpy.typing as npt

from control.messages import ZERO_DRIVE, Drive, FloatArray, LaserScan
from control.scan_filter import FilterParams, extract_points, front_cone_angles
from control.wall_fit import WallLine

BoolArray = npt.NDArray[np.bool_]
IntArray = npt.NDArray[np.int64]
_EMPTY = np.zeros(0, dtype=np.float64)
STANDING = 0.05  # m/s; below this the car stands, and scans compare for motion
SPEED_POLICIES: tuple[str, ...] = ("max", "measured")


class SafetyState(str, Enum):
    """The controller's state."""

    DRIVE = "drive"
    CAPPED = "capped"  # driving, with navigation's speed capped to what the path allows
    STOP = "stop"


class SafetyReason(str, Enum):
    """Why the state is what it is after this update."""

    CLEAR = "clear"  # DRIVE: the path is free for the planned speed
    CAPPED = "capped"  # CAPPED: the path is free only for a lower speed
    OBSTACLE = "obstacle"  # a point on the path within the stop distance
    TTC = "ttc"  # a point on the path reached sooner than ttc_threshold
    NO_PATH = "no_path"  # not even creep_speed fits the free length of the path
    HOLD = "hold"  # clear, but not yet for the hold time
    BLIND_ZONE = "blind_zone"  # an obstacle went below range_min and is not seen past
    NO_SCAN = "no_scan"  # no scan yet, or update() got None
    INCOMPLETE_SCAN = "incomplete_scan"  # bins missing: closed by a timeout, or a hole on the path
    STALE_SCAN = "stale_scan"  # the newest scan is older than stale_age
    BAD_SPEED = "bad_speed"  # no finite speed to reason with


@dataclass(frozen=True)
class SafetyParams:
    """Safety settings; names match ``[safety]`` in ``firmware_host/config.py``.

    ``wheelbase`` maps from ``follower.wheelbase``, ``max_steering`` and
    ``steering_rate`` from ``limits``, ``lidar_x``/``lidar_y`` from ``lidar.mount_*``.
    The rest without a config key are internal (see the module doc).
    """

    cone_deg: float = 180.0
    wall_tolerance: float = 0.15
    front_offset: float = 0.25
    rear_offset: float = 0.12
    half_width: float = 0.15
    corridor_margin: float = 0.05
    brake_decel: float = 4.0
    cap_decel: float = 2.0
    response_time: float = 0.3
    creep_speed: float = 0.3
    latency: float = 0.1
    margin: float = 0.25
    ttc_threshold: float = 0.4
    hold_time: float = 0.5
    hold_max: float = 4.0
    restop_window: float = 2.0
    stale_age: float = 0.25
    moving_margin: float = 0.5
    moving_memory: float = 2.0
    wheelbase: float = 0.325
    max_steering: float = 0.34
    steering_rate: float = 3.2
    outlier_k: float = 0.0
    wall_max_age: float = 0.3
    wall_max_residual: float = 0.08
    wall_max_angle_deg: float = 30.0
    lidar_x: float = 0.0  # m; the LIDAR's position in the scan's (robot) frame
    lidar_y: float = 0.0
    speed_policy: str = "max"
    blind_band: float = 0.1
    blind_min_returns: int = 3
    path_step: float = 0.05  # m between the path's sampled poses
    max_horizon: float = 12.0  # m; the path is never judged farther than this
    moving_min_points: int = 3
    moving_baseline: float = 0.3  # s between the scans compared for motion
    moving_lead: float = 3.0  # m past the cap's horizon where a compact object is a mover  # appeared points near the path that count as motion

    def __post_init__(self) -> None:
        if self.speed_policy not in SPEED_POLICIES:
            raise ValueError(f"speed_policy must be one of {SPEED_POLICIES}")
        for name in ("brake_decel", "cap_decel", "wheelbase", "path_step"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")


def bumper_x(p: SafetyParams) -> float:
    """The front bumper's x in the scan's (robot) frame: ``lidar_x + front_offset``."""
    return p.lidar_x + p.front_offset


def stop_distance(speed: float, p: SafetyParams) -> float:
    """``v^2/(2 brake_decel) + v latency + margin`` in m: the free length a stop needs."""
    v = max(speed, 0.0)
    return v * v / (2.0 * p.brake_decel) + v * p.latency + p.margin


def cap_distance(speed: float, p: SafetyParams) -> float:
    """``v^2/(2 cap_decel) + v (latency + response_time) + margin``: the free length the
    cap allows ``speed`` on. The drive's lag in following a lower speed is inside it, so
    a car slowing along the cap stays outside its stop distance."""
    v = max(speed, 0.0)
    return v * v / (2.0 * p.cap_decel) + v * (p.latency + p.response_time) + p.margin


def speed_for(free: float, p: SafetyParams) -> float:
    """The speed cap for ``free`` m of path: the inverse of ``cap_distance`` (inf if unbounded)."""
    if math.isinf(free):
        return math.inf
    room = free - p.margin
    if room <= 0.0:
        return 0.0
    a, t = p.cap_decel, p.latency + p.response_time
    return a * (-t + math.sqrt(t * t + 2.0 * room / a))


def wall_line_usable(line: WallLine | None, stamp: float, p: SafetyParams) -> bool:
    """Whether ``line`` may filter the cone scan stamped ``stamp`` (module doc, step 4).

    Fresh (within ``wall_max_age``), tight (residual within ``wall_max_residual``) and
    nearly parallel to the heading (within ``wall_max_angle_deg``): a steep line ahead
    is the wall the car drives into, not the one beside it.
    """
    if line is None or not abs(stamp - line.stamp) <= p.wall_max_age:
        return False
    if not line.residual_std <= p.wall_max_residual:
        return False
    return abs(line.nx) <= math.sin(math.radians(p.wall_max_angle_deg))


@dataclass(frozen=True, eq=False)
class PathPoses:
    """Rear-axle poses sampled along the path: position (m), heading (rad), travel ``s`` (m)."""

    x: FloatArray
    y: FloatArray
    yaw: FloatArray
    s: FloatArray


def path_poses(
    speed: float,
    steering_now: float,
    steering_cmd: float,
    horizon: float,
    p: SafetyParams,
    *,
    freeze_after: float = math.inf,
) -> PathPoses:
    """The kinematic-bicycle path from the origin over ``horizon`` m (module doc, step 2).

    The steering moves from ``steering_now`` toward ``steering_cmd`` at ``steering_rate``
    (time is travel over ``speed``, at least ``creep_speed``), bounded by ``max_steering``;
    after ``freeze_after`` s it stays where it got to (a stop holds the wheels).
    """
    n = max(math.ceil(max(horizon, 0.0) / p.path_step), 1) + 1
    s = np.arange(n, dtype=np.float64) * p.path_step
    lim = p.max_steering
    target = min(max(steering_cmd, -lim), lim)
    now = min(max(steering_now, -lim), lim)
    t = s / max(speed, p.creep_speed, 1e-3)
    reach = p.steering_rate * np.minimum(t, freeze_after)
    delta = now + np.clip(target - now, -reach, reach)
    kappa = np.tan(delta) / p.wheelbase
    # Heading after each step (midpoint curvature), then position by the mean heading.
    dyaw = 0.5 * (kappa[1:] + kappa[:-1]) * p.path_step
    yaw = np.concatenate(([0.0], np.cumsum(dyaw)))
    mid = 0.5 * (yaw[1:] + yaw[:-1])
    x = np.concatenate(([0.0], np.cumsum(np.cos(mid) * p.path_step)))
    y = np.concatenate(([0.0], np.cumsum(np.sin(mid) * p.path_step)))
    return PathPoses(x, y, yaw, s)


#: Poses tested together in :func:`first_contact`: a point is tested only against the
#: blocks of poses whose bounding box (grown by the footprint's radius) holds it.
_POSE_BLOCK = 16
#: m added to that radius: the box test must never drop a point the exact test keeps.
_BOX_SLACK = 1e-6


def first_contact(
    px: FloatArray, py: FloatArray, path: PathPoses, p: SafetyParams, widen: float = 0.0
) -> FloatArray:
    """Per point, the travel (m) along ``path`` before the footprint reaches it; inf if never.

    The footprint is ``[-rear_offset, bumper] x [-w, w]`` with ``w = half_width +
    corridor_margin + widen``. The travel is that of the last pose clear of the point
    (conservative by at most ``path_step``); a point inside the footprint now gives 0.
    """
    out = np.full(px.shape, np.inf)
    if px.size == 0:
        return out
    front, rear = bumper_x(p), -p.rear_offset
    w = p.half_width + p.corridor_margin + widen
    radius = math.hypot(max(abs(front), abs(rear)), w)
    reach = path.s[-1] + radius
    near = np.flatnonzero(np.hypot(px, py) <= reach)
    if near.size == 0:
        return out
    qx, qy = px[near], py[near]
    cos, sin = np.cos(path.yaw), np.sin(path.yaw)
    first = np.full(near.size, -1, dtype=np.intp)  # the first pose whose footprint holds it
    box = radius + _BOX_SLACK
    # Poses in order, a block at a time: a point inside a pose's footprint lies within
    # ``radius`` of that pose, so only the points in a block's grown bounding box are
    # tested against it, and a point found is not tested again (its first pose is known).
    for a in range(0, path.x.size, _POSE_BLOCK):
        bx, by = path.x[a : a + _POSE_BLOCK], path.y[a : a + _POSE_BLOCK]
        cand = np.flatnonzero(
            (first < 0)
            & (qx >= bx.min() - box)
            & (qx <= bx.max() + box)
            & (qy >= by.min() - box)
            & (qy <= by.max() + box)
        )
        if cand.size == 0:
            continue
        c, s = cos[a : a + _POSE_BLOCK, None], sin[a : a + _POSE_BLOCK, None]
        dx, dy = qx[cand][None, :] - bx[:, None], qy[cand][None, :] - by[:, None]
        lx = c * dx + s * dy
        ly = -s * dx + c * dy
        inside = (lx >= rear) & (lx <= front) & (np.abs(ly) <= w)
        hit = inside.any(axis=0)
        first[cand[hit]] = a + np.argmax(inside[:, hit], axis=0)
    hit = first >= 0
    travel = np.where(hit, path.s[np.maximum(first - 1, 0)], np.inf)
    travel[hit & (first == 0)] = 0.0
    out[near] = travel
    return out


def fill_holes(scan: LaserScan, previous: LaserScan | None, speed: float) -> LaserScan:
    """``scan`` with its uncovered bins read from ``previous`` where that scan covered them.

    One lost packet leaves a hole for one scan; the scan before, a scan period older, saw
    there, and its range less the car's travel since is what the bin holds now (for
    what stands still). Bins uncovered in both stay uncovered: unknown, never free.
    """
    covered = scan.covered
    if covered is None or previous is None or previous.covered is None:
        return scan
    same = (
        previous.ranges.size == scan.ranges.size
        and abs(previous.angle_min - scan.angle_min) < 1e-9
        and abs(previous.angle_increment - scan.angle_increment) < 1e-12
    )
    dt = scan.stamp - previous.stamp
    if not same or not 0.0 < dt <= 0.5 or bool(np.all(covered)):
        return scan
    fill = ~covered & previous.covered
    if not np.any(fill):
        return scan
    ranges = np.array(scan.ranges, dtype=np.float64)
    travelled = max(speed, 0.0) * dt
    ranges[fill] = np.maximum(np.asarray(previous.ranges)[fill] - travelled, 0.0)
    return dataclasses.replace(scan, ranges=ranges, covered=covered | fill)


def _filled_points(raw: LaserScan, scan: LaserScan, angles: FloatArray) -> BoolArray:
    """Which points (at bearings ``angles`` of ``scan``) ``fill_holes`` held from the scan
    before ``raw``: covered in ``scan`` but not in ``raw``."""
    out: BoolArray = np.zeros(angles.shape, dtype=bool)
    if raw.covered is None or scan.covered is None or scan.covered is raw.covered:
        return out
    n = scan.ranges.size
    inc = float(scan.angle_increment)
    if n == 0 or inc == 0.0:
        return out
    held: BoolArray = np.asarray(scan.covered, dtype=bool) & ~np.asarray(raw.covered, dtype=bool)
    turn = 2.0 * math.pi * math.copysign(1.0, inc)
    idx = np.rint(np.mod(angles - scan.angle_min, turn) / inc).astype(np.int64) % n
    out[:] = held[idx]
    return out


def uncovered_rays(
    scan: LaserScan, lo: float, hi: float, reach: float, step: float
) -> tuple[FloatArray, FloatArray]:
    """Points every ``step`` m out to ``reach`` along each bin in [lo, hi] no packet covered.

    Missing data is not free space: the whole ray stands in as an obstacle.
    """
    covered = scan.covered
    if covered is None or bool(np.all(covered)):
        return _EMPTY, _EMPTY
    angles = scan.angles[~covered]
    angles = angles[(angles >= lo) & (angles <= hi)]
    if angles.size == 0:
        return _EMPTY, _EMPTY
    r = np.arange(max(float(scan.range_min), step), reach + step, step)
    x = (r[None, :] * np.cos(angles)[:, None]).ravel()
    y = (r[None, :] * np.sin(angles)[:, None]).ravel()
    return x, y


@dataclass(frozen=True, eq=False)
class _Seen:
    """A past cone scan: its points, and their bearings (sorted) from the LIDAR."""

    stamp: float
    x: FloatArray
    y: FloatArray
    bearing: FloatArray
    range: FloatArray

    @classmethod
    def of(cls, x: FloatArray, y: FloatArray, stamp: float, p: SafetyParams) -> _Seen:
        b, r = _from_lidar(x, y, p)
        order = np.argsort(b)
        return cls(stamp, x, y, b[order], r[order])


def _from_lidar(x: FloatArray, y: FloatArray, p: SafetyParams) -> tuple[FloatArray, FloatArray]:
    dx, dy = x - p.lidar_x, y - p.lidar_y
    return np.arctan2(dy, dx), np.hypot(dx, dy)


def appeared(
    bx: FloatArray, by: FloatArray, seen: _Seen, resolution: float, p: SafetyParams
) -> BoolArray:
    """Points (in ``seen``'s frame) lying where that scan saw free space and nothing near.

    A point moved in when the past scan had a return farther out along the same LIDAR
    ray (free space where the point is now) and no return within a few centimetres of
    it. The rays are the LIDAR's, not the robot origin's: parallax would otherwise show
    the background past any near object as free. A bearing with no past return near is
    unknown and flags nothing (a bin with no return may be a dropout, not open air).
    """
    if bx.size == 0 or seen.bearing.size == 0:
        return np.zeros(bx.shape, dtype=bool)
    bearing, r = _from_lidar(bx, by, p)
    n = seen.bearing.size
    hi = np.clip(np.searchsorted(seen.bearing, bearing), 0, n - 1)
    lo = np.clip(hi - 1, 0, n - 1)
    pick = np.where(np.abs(seen.bearing[lo] - bearing) < np.abs(seen.bearing[hi] - bearing), lo, hi)
    ray = np.abs(seen.bearing[pick] - bearing) <= resolution
    freed = ray & (seen.range[pick] > r + 0.15 + 0.05 * r)
    if not np.any(freed):
        return freed
    gap = np.hypot(bx[freed, None] - seen.x[None, :], by[freed, None] - seen.y[None, :]).min(axis=1)
    out: BoolArray = freed.copy()
    out[freed] = gap > 0.1 + 0.02 * r[freed]
    return out


MAX_MOVER_POINTS = 400
COMPACT_SIZE = 1.0  # m; an object no larger than this may be a person, a door, a cart
PERSON_SIZE = 0.2  # m; and no smaller: a body across (a pole or a speck is not one)
OBJECT_GAP = 0.15  # m between neighbouring returns of one object
OBJECT_GAP_RATE = 0.05  # and this much of their range more


COLLINEAR_TOLERANCE = 0.05  # m off the line through an object, plus COLLINEAR_RATE of range
COLLINEAR_RATE = 0.01
COLLINEAR_POINTS = 5  # neighbours each side that must lie on it for it to be wall


def _on_wall_line(
    x: FloatArray, y: FloatArray, r: FloatArray, a: int, e: int, measured: BoolArray
) -> bool:
    """Whether the object ``[a, e]`` (inclusive) is a piece of a straight wall: its points
    lie on one line, and so do the measured neighbours either side of it (a gap cut the
    wall there; a person or a post stands off the wall behind it)."""
    if e - a < 2:
        return False
    px, py = x[a : e + 1], y[a : e + 1]
    cx, cy = float(px.mean()), float(py.mean())
    _, sv, vt = np.linalg.svd(np.column_stack((px - cx, py - cy)), full_matrices=False)
    nx, ny = float(vt[1, 0]), float(vt[1, 1])
    if sv[-1] / math.sqrt(px.size) > 0.5 * COLLINEAR_TOLERANCE:
        return False  # not straight: a body, a post
    n = x.size
    idx = np.concatenate(
        (
            np.arange(max(a - COLLINEAR_POINTS, 0), a),
            np.arange(e + 1, min(e + 1 + COLLINEAR_POINTS, n)),
        )
    )
    idx = idx[measured[idx]]
    if idx.size < 2:
        return False
    off = np.abs(nx * (x[idx] - cx) + ny * (y[idx] - cy))
    return bool(np.all(off <= COLLINEAR_TOLERANCE + COLLINEAR_RATE * r[idx]))


def compact_objects(x: FloatArray, y: FloatArray, filled: BoolArray | None = None) -> BoolArray:
    """Points of free-standing objects the size of a person (``PERSON_SIZE`` to
    ``COMPACT_SIZE`` across).

    Objects are runs of neighbouring points (in scan order) less than ``OBJECT_GAP`` plus
    ``OBJECT_GAP_RATE`` of their range apart (returns along a wall seen at a glancing
    angle spread with range). An object stands free when the points either side of it
    are farther by ``OBJECT_GAP`` (or there are none): a piece of wall does not, nor does a
    straight piece on one line with its neighbours (``_on_wall_line``: a wall a gap cut).
    ``filled``: points held from an earlier scan (``fill_holes``); they are still
    obstacles, but no evidence of an object: none is part of one, and an object next to
    them is not known to stand free (where they are, the wall may go on).
    """
    n = x.size
    out: BoolArray = np.zeros(n, dtype=bool)
    if n == 0:
        return out
    held = np.zeros(n, dtype=bool) if filled is None else np.asarray(filled, dtype=bool)
    r = np.hypot(x, y)
    step = np.hypot(np.diff(x), np.diff(y))
    cut = step > OBJECT_GAP + OBJECT_GAP_RATE * np.minimum(r[1:], r[:-1])
    # A filled point never joins a measured one into an object.
    cut |= held[1:] != held[:-1]
    label = np.concatenate(([0], np.cumsum(cut)))
    first = np.concatenate(([0], np.flatnonzero(cut) + 1))  # each object's first point
    # Objects are runs of consecutive points: each one's extent is a reduction over its run.
    lo_x, hi_x = np.minimum.reduceat(x, first), np.maximum.reduceat(x, first)
    lo_y, hi_y = np.minimum.reduceat(y, first), np.maximum.reduceat(y, first)
    size = np.hypot(hi_x - lo_x, hi_y - lo_y)
    small = (size <= COMPACT_SIZE) & (size >= PERSON_SIZE)
    last = np.concatenate((first[1:] - 1, [n - 1]))
    before = np.where(first > 0, r[np.maximum(first - 1, 0)], np.inf)
    after = np.where(last < n - 1, r[np.minimum(last + 1, n - 1)], np.inf)
    free = (before > r[first] + OBJECT_GAP) & (after > r[last] + OBJECT_GAP)
    # Next to held points the object's side is unknown: not free-standing on that evidence.
    free &= ~held[first] & ~held[np.maximum(first - 1, 0)] & ~held[np.minimum(last + 1, n - 1)]
    keep: BoolArray = small & free
    measured = ~held
    for j in np.flatnonzero(keep):
        if _on_wall_line(x, y, r, int(first[j]), int(last[j]), measured):
            keep[j] = False
    return keep[label]


def ego_motion(
    speed: float, steering: float, dt: float, wheelbase: float
) -> tuple[float, float, float]:
    """The car's motion over ``dt`` on a constant arc: ``(dx, dy, dyaw)`` in the old frame."""
    d = max(speed, 0.0) * max(dt, 0.0)
    dyaw = d * math.tan(steering) / wheelbase
    if abs(dyaw) <= 1e-9:
        return d, 0.0, dyaw
    return math.sin(dyaw) * d / dyaw, (1.0 - math.cos(dyaw)) * d / dyaw, dyaw


def _carry(
    movers: FloatArray, v: float, steering: float, dt: float, wheelbase: float
) -> FloatArray:
    """Mover points of the previous robot frame moved into the current one."""
    tx, ty, dyaw = ego_motion(v, steering, dt, wheelbase)
    c, s = math.cos(dyaw), math.sin(dyaw)
    x, y = movers[:, 0] - tx, movers[:, 1] - ty
    out: FloatArray = np.column_stack((c * x + s * y, -s * x + c * y, movers[:, 2]))
    return out


# Movers are culled by a box a little wider than the radius: a superset of those within
# it whatever the rounding of the differences, so the result is the full matrix's.
_BOX_SLACK = 1e-6


def _nearest_within(
    x: FloatArray, y: FloatArray, movers: FloatArray, radius: float
) -> tuple[BoolArray, IntArray]:
    """For each point, whether a mover lies within ``radius`` of it, and the first nearest
    such mover's index (meaningful only where one does).

    The same as the full (points x movers) distance matrix's ``min <= radius`` and
    ``argmin``, computed on the movers within the points' bounding box widened by
    ``radius``: any mover within ``radius`` of a point (and so every tie for its
    nearest) lies in that box, and the box keeps the movers' order.
    """
    hit: BoolArray = np.zeros(x.size, dtype=bool)
    nearest: IntArray = np.zeros(x.size, dtype=np.int64)
    if x.size == 0 or movers.size == 0:
        return hit, nearest
    reach = radius + _BOX_SLACK
    mx, my = movers[:, 0], movers[:, 1]
    cand = np.flatnonzero(
        (mx >= x.min() - reach)
        & (mx <= x.max() + reach)
        & (my >= y.min() - reach)
        & (my <= y.max() + reach)
    )
    if cand.size == 0:
        return hit, nearest
    cx, cy = mx[cand], my[cand]
    # Only the points within the candidates' box can have one within ``radius``.
    rows = np.flatnonzero(
        (x >= cx.min() - reach)
        & (x <= cx.max() + reach)
        & (y >= cy.min() - reach)
        & (y <= cy.max() + reach)
    )
    if rows.size == 0:
        return hit, nearest
    d = np.hypot(x[rows, None] - cx[None, :], y[rows, None] - cy[None, :])
    k = d.argmin(axis=1)
    hit[rows] = d[np.arange(rows.size), k] <= radius
    nearest[rows] = cand[k]
    return hit, nearest


def _stamped(x: FloatArray, y: FloatArray, stamp: float) -> FloatArray:
    out: FloatArray = np.column_stack((x, y, np.full(x.size, stamp)))
    return out


@dataclass(frozen=True, eq=False)
class SafetyStatus:
    """One update's verdict and what it saw (path points for visualisation).

    ``free_length`` is the travel along the commanded path before the footprint meets a
    point (any point, followed wall included), ``speed_cap`` the highest speed the path
    allows (``inf`` when nothing limits it; 0 in STOP).
    """

    state: SafetyState
    reason: SafetyReason
    stamp: float
    speed: float = 0.0
    stop_distance: float = 0.0
    free_length: float = math.inf
    speed_cap: float = 0.0
    closest_range: float | None = None  # m from the LIDAR, of the nearest point on the path
    closest_angle: float | None = None  # rad, robot frame
    closest_clearance: float | None = None  # m of travel along the path before contact
    min_ttc: float = math.inf
    kept_x: FloatArray = field(default_factory=lambda: _EMPTY)
    kept_y: FloatArray = field(default_factory=lambda: _EMPTY)
    n_cone: int = 0
    n_wall_dropped: int = 0
    n_uncovered: int = 0
    moving: bool = False
    blind_latched: bool = False

    @property
    def is_stop(self) -> bool:
        """True in STOP."""
        return self.state is SafetyState.STOP


class SafetyController:
    """The DRIVE/CAPPED/STOP controller. Feed it every cone scan; poll ``check_stale`` between."""

    def __init__(self, params: SafetyParams | None = None) -> None:
        self.params = params or SafetyParams()
        p = self.params
        self.cone = front_cone_angles(p.cone_deg)
        self._filter = FilterParams(outlier_k=p.outlier_k, min_points=0)
        self.state = SafetyState.STOP
        self._clear_since: float | None = None
        self._hold = p.hold_time  # the hold time now (module doc, 6)
        self._released_at: float | None = None  # stamp of the last release after an obstacle
        self._obstacle_stop = False  # this STOP is (also) an obstacle's
        self._last_stamp: float | None = None
        self._blind = False
        self._ever_released = False  # the start-up STOP (no data yet) needs no hold
        self._last_scan: LaserScan | None = None  # the last cone scan, for its holes' sake
        self._history: deque[_Seen] = deque()  # scans while standing, for telling motion
        self._movers = np.zeros((0, 3))  # x, y (robot frame, now) and when last seen
        self._last_motion: float | None = None
        self.status = SafetyStatus(SafetyState.STOP, SafetyReason.NO_SCAN, stamp=math.nan)
        self.stops = 0  # transitions into STOP
        self.scans = 0

    def command(self, steering: float = 0.0) -> Drive | None:
        """The stop command (zero speed, ``steering`` kept) while in STOP, else ``None``."""
        if self.state is not SafetyState.STOP:
            return None
        return ZERO_DRIVE if steering == 0.0 else Drive(0.0, steering)

    @property
    def speed_cap(self) -> float:
        """The speed navigation may drive at now: 0 in STOP, ``inf`` when unlimited."""
        return 0.0 if self.state is SafetyState.STOP else self.status.speed_cap

    def _set(self, status: SafetyStatus) -> SafetyStatus:
        if status.state is SafetyState.STOP and self.state is not SafetyState.STOP:
            self.stops += 1
        self.state = status.state
        self.status = status
        return status

    def _stop_now(self, reason: SafetyReason, stamp: float) -> SafetyStatus:
        self._clear_since = None
        return self._set(
            SafetyStatus(SafetyState.STOP, reason, stamp=stamp, blind_latched=self._blind)
        )

    def check_stale(self, now: float) -> SafetyStatus:
        """The watchdog: STOP when no scan has arrived for ``stale_age``; else the status."""
        if self._last_stamp is None:
            return self._stop_now(SafetyReason.NO_SCAN, now)
        if now - self._last_stamp > self.params.stale_age:
            return self._stop_now(SafetyReason.STALE_SCAN, now)
        return self.status

    def _speed(self, measured: float, fresh: bool, sent: float) -> float:
        if fresh and math.isfinite(measured):
            if self.params.speed_policy == "max" and math.isfinite(sent):
                v = max(measured, sent)
            else:
                v = measured
        else:
            v = sent
        return max(v, 0.0) if math.isfinite(v) else math.nan

    def update(
        self,
        scan: LaserScan | None,
        wall_line: WallLine | None,
        now: float,
        measured_speed: float,
        speed_fresh: bool,
        commanded_speed: float,
        *,
        steering: float = 0.0,
        steering_now: float | None = None,
        sent_speed: float | None = None,
    ) -> SafetyStatus:
        """One step with the newest cone scan; see the module doc for the rules.

        ``commanded_speed`` is the speed navigation plans (the horizon and the cap are
        judged for it), ``steering`` the steering it commands, ``steering_now`` the
        servo's present command (default ``steering``) and ``sent_speed`` the speed last
        sent to the VESC (default ``commanded_speed``).
        """
        p = self.params
        if scan is None:
            return self._stop_now(SafetyReason.NO_SCAN, now)
        if not scan.complete:
            # Missing bins read inf (free): an obstacle there would be invisible.
            return self._stop_now(SafetyReason.INCOMPLETE_SCAN, now)
        self.scans += 1
        stamp = float(scan.stamp)
        if self._last_stamp is None or stamp > self._last_stamp:
            self._last_stamp = stamp
        if not math.isfinite(stamp) or now - stamp > p.stale_age:
            return self._stop_now(SafetyReason.STALE_SCAN, now)
        sent = commanded_speed if sent_speed is None else sent_speed
        v = self._speed(measured_speed, speed_fresh, sent)
        plan = max(commanded_speed, v) if math.isfinite(commanded_speed) else v
        if not math.isfinite(v):
            return self._stop_now(SafetyReason.BAD_SPEED, stamp)
        steer_now = steering if steering_now is None else steering_now

        lo, hi = self.cone
        raw = scan
        scan, self._last_scan = fill_holes(scan, self._last_scan, v), scan
        pts = extract_points(scan, lo, hi, self._filter)
        x, y, r, a = pts.x, pts.y, pts.ranges, pts.angles
        filled = _filled_points(raw, scan, a)
        d_stop = stop_distance(v, p)
        horizon = min(max(cap_distance(max(plan, p.creep_speed), p), d_stop), p.max_horizon)
        v_path = max(v, p.creep_speed)
        # The stop rule judges the stop itself: the command for the latency, then braking
        # with the wheels where they got to. The cap judges the command held (module doc, 2).
        reach_stop = max(d_stop, v * p.ttc_threshold)  # far enough to judge the TTC too
        stop_path = path_poses(v_path, steer_now, steering, reach_stop, p, freeze_after=p.latency)
        # The command's path, judged a little past the cap's horizon so a person ahead is
        # known as a mover before the car is near (module doc).
        cap_path = path_poses(
            v_path, steer_now, steering, min(horizon + p.moving_lead, p.max_horizon), p
        )

        # Things that move: points near where something moved are judged on a footprint
        # widened by moving_margin (module doc).
        compact = compact_objects(x, y, filled)
        moved = self._track_motion(x, y, compact, v, steer_now, stamp, abs(scan.angle_increment))
        ux, uy = uncovered_rays(
            scan, lo, hi, float(cap_path.s[-1]) + bumper_x(p) + 1.0, p.path_step
        )

        def reach(path: PathPoses) -> tuple[FloatArray, FloatArray]:
            travel = first_contact(x, y, path, p)
            if moved.any():
                widened = first_contact(x, y, path, p, widen=p.moving_margin)
                travel = np.minimum(travel, np.where(moved, widened, np.inf))
            return travel, first_contact(ux, uy, path, p)

        travel_stop, holes_stop = reach(stop_path)
        travel_cap, holes_cap = reach(cap_path)
        hole_stop = float(holes_stop.min()) if holes_stop.size else math.inf
        hole_cap = float(holes_cap.min()) if holes_cap.size else math.inf
        travel = np.minimum(travel_stop, travel_cap)
        on_path = np.isfinite(travel)
        # A compact object in the way may be a person: it becomes a mover (module doc), and
        # stays one while it stands within the berth the car gives it.
        self._suspect(x, y, on_path & compact, stamp)
        moving = bool(moved.any())

        on_wall = np.zeros(x.shape, dtype=bool)
        if wall_line_usable(wall_line, stamp, p):
            assert wall_line is not None
            # Move the line into this scan's frame: the car went v*dt forward since.
            c = wall_line.distance - wall_line.nx * v * (stamp - wall_line.stamp)
            on_wall = np.abs(wall_line.nx * x + wall_line.ny * y - c) < p.wall_tolerance
            # Never drop what the path reaches within the stop distance (module doc, 4).
            on_wall &= ~(travel < d_stop)
        free = min(float(travel_stop.min()) if x.size else math.inf, hole_stop)
        capping = travel_cap[~on_wall]
        cap_free = min(float(capping.min()) if capping.size else math.inf, hole_cap)
        cap = speed_for(cap_free, p) if cap_free <= horizon else math.inf
        along = min(float(travel_cap.min()) if x.size else math.inf, hole_cap)
        ttc_stop = free / v if v > 0.0 else math.inf
        min_ttc = min(free, along) / v if v > 0.0 else math.inf
        n_uncovered = int(np.count_nonzero(np.isfinite(holes_cap)))

        kx, ky, kr, ka, kt = x[on_path], y[on_path], r[on_path], a[on_path], travel[on_path]
        closest: tuple[float | None, float | None, float | None] = (None, None, None)
        if kx.size:
            i = int(np.lexsort((kr, kt))[0])  # reached first, then nearest the LIDAR
            closest = (float(kr[i]), float(ka[i]), float(kt[i]))

        def verdict(state: SafetyState, reason: SafetyReason) -> SafetyStatus:
            return self._set(
                SafetyStatus(
                    state,
                    reason,
                    stamp=stamp,
                    speed=v,
                    stop_distance=d_stop,
                    free_length=along,
                    speed_cap=0.0 if state is SafetyState.STOP else cap,
                    closest_range=closest[0],
                    closest_angle=closest[1],
                    closest_clearance=closest[2],
                    min_ttc=min_ttc,
                    kept_x=kx,
                    kept_y=ky,
                    n_cone=pts.n,
                    n_wall_dropped=int(np.count_nonzero(on_wall & on_path)),
                    n_uncovered=n_uncovered,
                    moving=moving,
                    blind_latched=self._blind,
                )
            )

        reason: SafetyReason | None = None
        if free < d_stop:
            reason = SafetyReason.OBSTACLE
        elif ttc_stop < p.ttc_threshold:
            reason = SafetyReason.TTC
        elif cap < p.creep_speed:
            reason = SafetyReason.NO_PATH
        if reason is not None and min(hole_stop, hole_cap) <= min(free, cap_free):
            # What stops the car is a hole in the data on its path, not a thing seen there.
            reason = SafetyReason.INCOMPLETE_SCAN
        if reason is not None:
            if not self._obstacle_stop:
                self._back_off(stamp)
            hit = travel < max(d_stop, 0.0 if math.isinf(cap_free) else cap_free + p.path_step)
            if np.any(hit):
                sensor_range = np.hypot(x[hit] - p.lidar_x, y[hit] - p.lidar_y)
                if float(sensor_range.min()) < float(scan.range_min) + p.blind_band:
                    self._blind = True
            self._clear_since = None
            return verdict(SafetyState.STOP, reason)
        if self._blind:
            # Evidence past the blind zone: returns on the path's long extension.
            far = path_poses(p.creep_speed, steer_now, steering, p.max_horizon, p)
            seen_past = int(np.count_nonzero(np.isfinite(first_contact(x, y, far, p))))
            if seen_past < p.blind_min_returns:
                self._clear_since = None
                return verdict(SafetyState.STOP, SafetyReason.BLIND_ZONE)
            self._blind = False
        if self.state is SafetyState.STOP and self._ever_released:
            if self._clear_since is None:
                self._clear_since = stamp
            if stamp - self._clear_since < self._hold:
                return verdict(SafetyState.STOP, SafetyReason.HOLD)
            if self._obstacle_stop:
                self._released_at = stamp
                self._obstacle_stop = False
        elif self._released_at is not None and stamp - self._released_at >= p.restop_window:
            self._hold = p.hold_time  # driven clear long enough: back to the base hold
        self._ever_released = True
        if cap < plan:
            return verdict(SafetyState.CAPPED, SafetyReason.CAPPED)
        return verdict(SafetyState.DRIVE, SafetyReason.CLEAR)

    def _track_motion(
        self,
        x: FloatArray,
        y: FloatArray,
        compact: BoolArray,
        v: float,
        steering: float,
        stamp: float,
        resolution: float,
    ) -> BoolArray:
        """Which points ahead of the bumper lie within ``moving_margin`` of a mover.

        Movers are compact objects (``compact_objects``) that may move: one that was on
        the path (a person may step back into it as the car goes by), or points that appeared, while
        the car stood, where a scan ``moving_baseline`` s before saw free space (standing,
        scans compare exactly). They are carried along by the car's own motion (speed and
        steering) and follow the object while it is seen near them, and are forgotten
        ``moving_memory`` s after it was last on the path (widened for it) or seen moving.
        """
        p = self.params
        movers = self._movers
        if movers.size and self._last_motion is not None:
            movers = _carry(movers, v, steering, stamp - self._last_motion, p.wheelbase)
        self._last_motion = stamp
        if movers.size and x.size:
            # Follow a mover while it is seen: compact points next to one are it, now. They
            # keep its stamp, so a thing that stays out of the path is forgotten in time.
            rows = np.flatnonzero(compact)
            hit, nearest = _nearest_within(x[rows], y[rows], movers, 0.5 * p.moving_margin)
            near = rows[hit]
            follow = np.column_stack((x[near], y[near], movers[nearest[hit], 2]))
            movers = np.vstack((movers, follow))
        if v > STANDING:
            self._history.clear()
        else:
            base = next(
                (h for h in reversed(self._history) if stamp - h.stamp >= p.moving_baseline), None
            )
            self._history.append(_Seen.of(x, y, stamp, p))
            while stamp - self._history[0].stamp > 2.0 * p.moving_baseline:
                self._history.popleft()
            if base is not None and x.size:
                new = appeared(x, y, base, 2.0 * resolution, p) & compact
                if np.count_nonzero(new) >= p.moving_min_points:
                    movers = np.vstack((movers, _stamped(x[new], y[new], stamp)))
        movers = movers[stamp - movers[:, 2] <= p.moving_memory]
        if len(movers) > MAX_MOVER_POINTS:  # keep the newest sightings
            movers = movers[np.argsort(movers[:, 2])[-MAX_MOVER_POINTS:]]
        self._movers = movers
        if movers.size == 0 or x.size == 0:
            return np.zeros(x.shape, dtype=bool)
        # Only what is ahead: something moving beside the car's flank is not on a path the
        # car can avoid by stopping.
        out: BoolArray = x > bumper_x(p)
        rows = np.flatnonzero(out)
        out[rows] = _nearest_within(x[rows], y[rows], movers, p.moving_margin)[0]
        return out

    def _suspect(self, x: FloatArray, y: FloatArray, sel: BoolArray, stamp: float) -> None:
        """A compact object on the path may move (a person): track it as a mover."""
        if np.any(sel):
            self._movers = np.vstack((self._movers, _stamped(x[sel], y[sel], stamp)))

    @property
    def hold(self) -> float:
        """The hold time (s) a release waits for now: ``hold_time``, or more after re-stops."""
        return self._hold

    def _back_off(self, stamp: float) -> None:
        # An obstacle stops the car: soon after a release, the next release waits longer.
        self._obstacle_stop = True
        p = self.params
        again = self._released_at is not None and stamp - self._released_at < p.restop_window
        self._hold = max(p.hold_time, min(2.0 * self._hold, p.hold_max)) if again else p.hold_time
