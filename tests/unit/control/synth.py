"""Synthetic robot-frame scans: exact ray casting against line segments."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from control.messages import FloatArray, LaserScan

Segment = tuple[tuple[float, float], tuple[float, float]]
BIN = math.radians(0.25)


def cast(angles: FloatArray, segments: Sequence[Segment]) -> FloatArray:
    """Range to the nearest segment along each beam from the origin (inf if none)."""
    dx, dy = np.cos(angles), np.sin(angles)
    best = np.full(angles.size, np.inf)
    for (x1, y1), (x2, y2) in segments:
        ex, ey = x2 - x1, y2 - y1
        den = dx * ey - dy * ex
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (x1 * ey - y1 * ex) / den  # distance along the beam
            u = (x1 * dy - y1 * dx) / den  # position along the segment
        hit = (np.abs(den) > 1e-12) & (t > 0) & (u >= 0) & (u <= 1)
        best = np.where(hit & (t < best), t, best)
    return best


def make_scan(
    segments: Sequence[Segment],
    *,
    stamp: float = 0.0,
    angle_min: float = -math.pi,
    n: int = 1440,
    range_min: float = 0.05,
    range_max: float = 30.0,
    noise: float = 0.0,
    seed: int = 0,
) -> LaserScan:
    """A full-circle (by default) scan of ``segments``; ``noise`` is Gaussian sigma in m."""
    inc = 2 * math.pi / n
    angles = angle_min + inc * np.arange(n)
    r = cast(np.asarray(angles, dtype=np.float64), segments)
    if noise > 0:
        rng = np.random.default_rng(seed)
        r = r + rng.normal(0.0, noise, size=r.size)
    r = np.where(r > range_max, np.inf, r)
    return LaserScan(
        angle_min=angle_min,
        angle_increment=inc,
        ranges=r,
        stamp=stamp,
        oldest=stamp - 0.1,
        received=stamp,
        range_min=range_min,
        range_max=range_max,
    )


def wall(y: float, x0: float = -10.0, x1: float = 10.0) -> Segment:
    """A wall parallel to x at lateral offset ``y``."""
    return ((x0, y), (x1, y))


def rotated_wall(y: float, yaw: float, length: float = 20.0) -> Segment:
    """The wall ``y = const`` seen by a car yawed by ``yaw`` (left positive) at the origin."""
    c, s = math.cos(-yaw), math.sin(-yaw)
    pts = [(-length, y), (length, y)]
    (ax, ay), (bx, by) = ((c * px - s * py, s * px + c * py) for px, py in pts)
    return ((ax, ay), (bx, by))


def scan_from_ranges(
    ranges: Sequence[float] | FloatArray,
    *,
    angle_min: float,
    angle_increment: float,
    stamp: float = 0.0,
    range_min: float = 0.0,
    range_max: float = float("inf"),
) -> LaserScan:
    """A scan from explicit ranges."""
    r = np.asarray(ranges, dtype=np.float64)
    return LaserScan(
        angle_min=angle_min,
        angle_increment=angle_increment,
        ranges=r,
        stamp=stamp,
        oldest=stamp,
        received=stamp,
        range_min=range_min,
        range_max=range_max,
    )


def corner(side: str, front: float, d: float = 1.0) -> list[Segment]:
    """The followed wall at ``d`` on ``side`` meeting a front wall ``front`` m ahead."""
    s = 1.0 if side == "left" else -1.0
    return [((-10.0, s * d), (front, s * d)), ((front, s * d), (front, -s * 5.0))]


def box(x0: float, x1: float, y0: float, y1: float) -> list[Segment]:
    """An axis-aligned box obstacle (four segments)."""
    return [
        ((x0, y0), (x1, y0)),
        ((x1, y0), (x1, y1)),
        ((x1, y1), (x0, y1)),
        ((x0, y1), (x0, y0)),
    ]
