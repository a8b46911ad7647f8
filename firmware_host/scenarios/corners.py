"""The ``corners`` suite and its worlds, generated: ``python -m firmware_host.scenarios.corners``.

Writes ``drivers/sim/worlds/{narrow_corridor,t_junction,recess_doorway,hairpin,s_bend}.toml``
and ``firmware_host/scenarios/suites/corners/*.toml``; ``tests/scenarios/test_corners_suite.py``
checks that the committed files are what this writes.

The worlds (corridor widths measured square to the walls). Each is a course a car can
follow for good on either side: its feature comes first, on the way from the start (the
suite's cases start and end there), and corridors of the same width lead back to the start,
so ``racecar sim --world NAME`` never ends in a dead end (the car never reverses):

- ``narrow_corridor``: 1.6 m wide, 12 m straight, a 90 deg left corner, 8 m, a 90 deg right
  corner, 8 m (the opposite wall 0.8-1.1 m away; each side meets an inside and an outside
  corner); then four more right corners round a 1.4 m island lead back to the start.
- ``t_junction``: a 2 m stem ending in a 2 m cross corridor: the followed wall ends with a
  wall ahead; following right the car must turn right, following left, left. The cross
  corridor and the stem's far end are the two sides of a 2 m ring round two islands, the
  stem between them (a theta): either side comes back into the stem and meets the T again.
- ``recess_doorway``: a 2.4 m corridor; in each wall a 0.3 x 1.0 m recess and a 0.5 x 1.5 m
  doorway (depth x length), the left wall's 3 m after the right wall's. The left wall is a
  2.4 m divider with a parallel return corridor beyond it (a racetrack).
- ``hairpin``: a 180 deg turn round the end of a 1.5 m wide divider between two 2 m corridors
  (the left wall is the divider: two outside corners; the right, the outer wall: two inside);
  the other end of the divider is a 2 m hairpin too.
- ``s_bend``: a 2 m corridor bending 90 deg left then 90 deg right on 3 m centre-line radii;
  then four right corners round a 1 m island lead back to the start.

The suite: every world x both sides x 1, 2, 3 m/s x 10 and 20 Hz scans (600 / 1200 RPM),
following at 0.5 m (and at 0.8 m, the centre line, in the narrow corridor). Each case
starts 0.3-1.5 m off the set distance (as far as the corridor allows) and headed up to 45
deg toward or away from the wall, the combination chosen by the case's index among the
starts whose footprint is at least 0.3 m from every wall (so the car can leave without
reversing: turning at full lock to the corridor's direction keeps it 0.15 m clear). Passing
is reaching the goal with no contact.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from drivers.sim.vehicle import VehicleParams

Point = tuple[float, float]
Segment = tuple[float, float, float, float]

ROOT = Path(__file__).resolve().parents[2]
WORLDS_DIR = ROOT / "drivers" / "sim" / "worlds"
SUITE_DIR = ROOT / "firmware_host" / "scenarios" / "suites" / "corners"

SPEEDS = (1.0, 2.0, 3.0)
RATES = ((10, 600), (20, 1200))  # (scan Hz, RPM)
START_CLEARANCE = 0.3  # m from the footprint to any wall at the start
LEAVE_CLEARANCE = 0.15  # m kept while turning away at full lock (the start can be left)


@dataclass(frozen=True)
class CornerWorld:
    """A world and how the suite drives it."""

    name: str
    description: str
    polylines: tuple[tuple[Point, ...], ...]
    start: tuple[float, float, float]  # the lane's start: x, centre-line y, yaw
    lane_half: float  # half the corridor's width at the start
    goals: dict[str, Point]  # per side
    length: float  # m of path from start to goal
    notes: str = ""


def _arc(cx: float, cy: float, r: float, a0: float, a1: float, n: int = 12) -> list[Point]:
    return [
        (round(cx + r * math.cos(a), 4), round(cy + r * math.sin(a), 4))
        for a in np.linspace(a0, a1, n + 1)
    ]


def worlds() -> list[CornerWorld]:
    """The five worlds (module doc)."""
    h = 0.8
    narrow = CornerWorld(
        "narrow_corridor",
        "1.6 m corridor loop: 12 m, a 90 deg left corner, 8 m, a 90 deg right corner, 8 m, back",
        (
            # The loop's centre line: (0, 0) east, north at x 12, east at y 8, south at
            # x 22, west at y -3, north at x -2.5; the walls h either side of it.
            (
                (-2.5 + h, -h),
                (12 + h, -h),
                (12 + h, 8 - h),
                (22 - h, 8 - h),
                (22 - h, -3 + h),
                (-2.5 + h, -3 + h),
                (-2.5 + h, -h),
            ),
            (
                (-2.5 - h, h),
                (12 - h, h),
                (12 - h, 8 + h),
                (22 + h, 8 + h),
                (22 + h, -3 - h),
                (-2.5 - h, -3 - h),
                (-2.5 - h, h),
            ),
        ),
        (0.5, 0.0, 0.0),
        h,
        {"left": (18.0, 8.0), "right": (18.0, 8.0)},
        26.0,
        "following right the left corner is inside and the right one outside; left, the reverse;"
        " four right corners lead back",
    )
    tee = CornerWorld(
        "t_junction",
        "a 2 m stem ending in a 2 m cross corridor (T): follow round on the chosen side, and back",
        (
            ((-3.0, -8.0), (12.0, -8.0), (12.0, 8.0), (-3.0, 8.0), (-3.0, -8.0)),
            ((-1.0, 1.0), (10.0, 1.0), (10.0, 6.0), (-1.0, 6.0), (-1.0, 1.0)),
            ((-1.0, -1.0), (10.0, -1.0), (10.0, -6.0), (-1.0, -6.0), (-1.0, -1.0)),
        ),
        (0.5, 0.0, 0.0),
        1.0,
        {"left": (11.0, 5.0), "right": (11.0, -5.0)},
        15.0,
        "a ring round two islands with the stem between them: either side comes back to the T",
    )
    y = 1.2

    def notch(x0: float, length: float, depth: float, side: float) -> list[Point]:
        yw, yb = side * y, side * (y + depth)
        return [(x0, yw), (x0, yb), (x0 + length, yb), (x0 + length, yw)]

    # A racetrack: the outer wall (the right wall from the start) and a 2.4 m divider (the
    # left wall), 2.4 m passages round both of the divider's ends.
    right = [(-1.0 - 2 * y, -y), *notch(6.0, 1.0, 0.3, -1.0), *notch(13.0, 1.5, 0.5, -1.0)]
    right += [(28.0 + 2 * y, -y), (28.0 + 2 * y, 5 * y), (-1.0 - 2 * y, 5 * y), right[0]]
    left = [(-1.0, y), *notch(9.0, 1.0, 0.3, 1.0), *notch(16.0, 1.5, 0.5, 1.0), (28.0, y)]
    left += [(28.0, 3 * y), (-1.0, 3 * y), left[0]]
    recess = CornerWorld(
        "recess_doorway",
        "2.4 m racetrack; each wall has a 0.3 x 1.0 m recess and a 0.5 x 1.5 m doorway",
        (tuple(right), tuple(left)),
        (0.5, 0.0, 0.0),
        y,
        {"left": (24.0, 0.7), "right": (24.0, -0.7)},
        24.0,
        "right wall: recess x 6-7, doorway x 13-14.5; left wall: recess x 9-10, doorway x 16-17.5;"
        " a racetrack round the left wall's divider",
    )
    hairpin = CornerWorld(
        "hairpin",
        "a 180 deg turn round each end of a 1.5 m divider between two 2 m corridors",
        (
            ((0.0, -0.75), (12.0, -0.75), (12.0, 0.75), (0.0, 0.75), (0.0, -0.75)),
            ((-2.0, -2.75), (14.0, -2.75), (14.0, 2.75), (-2.0, 2.75), (-2.0, -2.75)),
        ),
        (0.5, -1.75, 0.0),
        1.0,
        {"left": (2.0, 1.25), "right": (2.0, 2.25)},
        28.0,
        "the left wall is the divider (outside corners), the right the outer wall (inside);"
        " both ends are hairpins",
    )
    # S: straight to (3, 0), left on a 3 m radius about (3, 3) to (6, 3), right on 3 m about
    # (9, 3) to (9, 6), straight to (15, 6); walls 1 m either side of that centre line. The
    # way back: east to x 17, south to y -3, west to x -3, north to the start (a 1 m island).
    r_in, r_out = 2.0, 4.0
    s_right = [(-2.0, -1.0), (3.0, -1.0), *_arc(3.0, 3.0, r_out, -math.pi / 2, 0.0)[1:]]
    s_right += [*_arc(9.0, 3.0, r_in, math.pi, math.pi / 2)[1:], (16.0, 5.0)]
    s_right += [(16.0, -2.0), (-2.0, -2.0), (-2.0, -1.0)]
    s_left = [(-4.0, 1.0), (3.0, 1.0), *_arc(3.0, 3.0, r_in, -math.pi / 2, 0.0)[1:]]
    s_left += [*_arc(9.0, 3.0, r_out, math.pi, math.pi / 2)[1:], (18.0, 7.0)]
    s_left += [(18.0, -4.0), (-4.0, -4.0), (-4.0, 1.0)]
    sbend = CornerWorld(
        "s_bend",
        "2 m corridor loop: 90 deg left then 90 deg right on 3 m centre-line radii, back",
        (tuple(s_right), tuple(s_left)),
        (0.5, 0.0, 0.0),
        1.0,
        {"left": (12.5, 6.5), "right": (12.5, 5.5)},
        17.0,
        "four right corners round a 1 m island lead back to the start",
    )
    return [narrow, tee, recess, hairpin, sbend]


def world_toml(w: CornerWorld) -> str:
    """The world file's text."""
    lines = [
        "# Generated by python -m firmware_host.scenarios.corners (the corners suite's world).",
        f"# {w.notes}" if w.notes else "#",
        f'name = "{w.name}"',
        f'description = "{w.description}"',
        "wall_height = 0.6",
        "",
        "polylines = [",
    ]
    for pl in w.polylines:
        pts = ", ".join(f"[{x:g}, {y:g}]" for x, y in pl)
        lines.append(f"  [{pts}],")
    lines += [
        "]",
        "",
        "[start]",
        f"x = {w.start[0]:g}",
        f"y = {w.start[1]:g}",
        f"yaw = {w.start[2]:g}",
        "",
        "[recommended]",
        f"corridor_width = {2 * w.lane_half:g}",
        "distance = 0.5",
        "",
    ]
    return "\n".join(lines)


def _segments(w: CornerWorld) -> list[Segment]:
    out: list[Segment] = []
    for pl in w.polylines:
        for (x0, y0), (x1, y1) in itertools.pairwise(pl):
            out.append((x0, y0, x1, y1))
    return out


def footprint_clearance(w: CornerWorld, x: float, y: float, yaw: float) -> float:
    """The smallest distance (m) from the car's footprint at the pose to any wall."""
    vp = VehicleParams()
    xmin, xmax, ymin, ymax = vp.footprint_local()
    u = np.linspace(0.0, 1.0, 12)
    px = np.concatenate(
        [xmin + (xmax - xmin) * u, np.full(12, xmax), xmax - (xmax - xmin) * u, np.full(12, xmin)]
    )
    py = np.concatenate(
        [np.full(12, ymin), ymin + (ymax - ymin) * u, np.full(12, ymax), ymax - (ymax - ymin) * u]
    )
    c, s = math.cos(yaw), math.sin(yaw)
    wx, wy = x + c * px - s * py, y + s * px + c * py
    best = math.inf
    for x0, y0, x1, y1 in _segments(w):
        ex, ey = x1 - x0, y1 - y0
        t = np.clip(((wx - x0) * ex + (wy - y0) * ey) / (ex * ex + ey * ey), 0.0, 1.0)
        best = min(best, float(np.min(np.hypot(wx - x0 - t * ex, wy - y0 - t * ey))))
    return best


def can_leave(w: CornerWorld, x: float, y: float, yaw: float, lane_yaw: float) -> bool:
    """Whether the car can drive off without reversing: turning at full lock toward the
    lane's direction (``lane_yaw``) until parallel to it keeps the footprint
    ``LEAVE_CLEARANCE`` from every wall."""
    vp = VehicleParams()
    radius = vp.wheelbase / math.tan(vp.max_steering)
    turn = math.copysign(1.0, lane_yaw - yaw) if abs(lane_yaw - yaw) > 1e-9 else 0.0
    step = 0.05
    for _ in range(200):
        if footprint_clearance(w, x, y, yaw) < LEAVE_CLEARANCE:
            return False
        if turn == 0.0 or (lane_yaw - yaw) * turn <= 0.0:
            return True
        yaw += turn * step / radius
        x += step * math.cos(yaw)
        y += step * math.sin(yaw)
    return True


def starts(
    w: CornerWorld, side: str, distance: float
) -> list[tuple[float, float, float, float, float]]:
    """Feasible starts ``(x, y, yaw, offset, heading_deg)``: the set line moved 0.3-1.5 m
    (either way) and headed -45..45 deg toward (+) or away from the followed wall."""
    s = 1.0 if side == "left" else -1.0
    x0, yc, _ = w.start
    y_set = yc + s * (w.lane_half - distance)
    out = []
    for off in (0.3, -0.3, 0.6, -0.6, 1.0, -1.0, 1.3, 1.5, -1.5):  # + is farther from the wall
        for hd in (0.0, 20.0, -20.0, 45.0, -45.0):
            y = y_set - s * off
            yaw = s * math.radians(hd)
            in_lane = abs(y - yc) < w.lane_half
            clear = in_lane and footprint_clearance(w, x0, y, yaw) >= START_CLEARANCE
            if clear and can_leave(w, x0, y, yaw, w.start[2]):
                out.append((x0, y, yaw, off, hd))
    return out


def cases() -> list[tuple[str, str]]:
    """Every case as ``(file name, TOML text)``."""
    out: list[tuple[str, str]] = []
    k = 0
    for w in worlds():
        dists = (0.5, 0.8) if w.name == "narrow_corridor" else (0.5,)
        for d in dists:
            for side in ("left", "right"):
                cand = starts(w, side, d)
                for v in SPEEDS:
                    for hz, rpm in RATES:
                        x, y, yaw, off, hd = cand[k % len(cand)]
                        k += 1
                        gx, gy = w.goals[side]
                        name = f"{w.name}_{side}_d{d:g}_v{v:g}_{hz}hz"
                        timeout = round(w.length / min(v, 1.0) * 1.5 + 10.0, 1)
                        toward = "toward" if hd > 0 else "away from" if hd < 0 else "parallel to"
                        text = "\n".join(
                            [
                                "# Generated by python -m firmware_host.scenarios.corners.",
                                f'name = "{name}"',
                                f'description = "{w.name}: {side} wall at {d:g} m, {v:g} m/s, '
                                f"{hz} Hz scan; start {off:+g} m off the set distance, "
                                f'{abs(hd):g} deg {toward} the wall"',
                                "",
                                "[world]",
                                f'builtin = "{w.name}"',
                                "",
                                "[start]",
                                f"x = {x:g}",
                                f"y = {y:.4f}",
                                f"yaw = {yaw:.4f}",
                                "",
                                "[goal]",
                                f"x = {gx:g}",
                                f"y = {gy:g}",
                                "radius = 1.0",
                                "",
                                "[run]",
                                f"timeout = {timeout:g}",
                                "trials = 1",
                                "seed = 1",
                                "",
                                "[follower]",
                                f'side = "{side}"',
                                f"distance = {d:g}",
                                f"speed = {v:g}",
                                "",
                                "[lidar]",
                                f"rpm = {rpm}",
                                "",
                                "[expect]",
                                "collisions = 0",
                                "reach_goal = true",
                                "",
                            ]
                        )
                        out.append((f"{name}.toml", text))
    return out


def main() -> None:
    """Write the worlds and the suite (module doc)."""
    for w in worlds():
        (WORLDS_DIR / f"{w.name}.toml").write_text(world_toml(w))
    SUITE_DIR.mkdir(parents=True, exist_ok=True)
    for old in SUITE_DIR.glob("*.toml"):
        old.unlink()
    for name, text in cases():
        (SUITE_DIR / name).write_text(text)


if __name__ == "__main__":  # pragma: no cover
    main()
