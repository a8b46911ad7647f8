"""``first_contact`` (blocks of poses, each tested only against nearby points) against the
dense test of every point against every pose: the same travel for every point."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from control.safety import PathPoses, SafetyParams, bumper_x, first_contact, path_poses

FloatArray = np.ndarray


def dense_first_contact(
    px: FloatArray, py: FloatArray, path: PathPoses, p: SafetyParams, widen: float = 0.0
) -> FloatArray:
    """The reference: every point against every pose at once (the former implementation)."""
    out = np.full(px.shape, np.inf)
    if px.size == 0:
        return out
    front, rear = bumper_x(p), -p.rear_offset
    w = p.half_width + p.corridor_margin + widen
    c, s = np.cos(path.yaw)[:, None], np.sin(path.yaw)[:, None]
    dx, dy = px[None, :] - path.x[:, None], py[None, :] - path.y[:, None]
    lx = c * dx + s * dy
    ly = -s * dx + c * dy
    inside = (lx >= rear) & (lx <= front) & (np.abs(ly) <= w)
    hit = inside.any(axis=0)
    k = np.argmax(inside, axis=0)
    out = np.where(hit, path.s[np.maximum(k - 1, 0)], np.inf)
    out[hit & (k == 0)] = 0.0
    return out


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    steering=st.floats(-0.4, 0.4),
    steering_now=st.floats(-0.4, 0.4),
    horizon=st.floats(0.0, 6.0),
    widen=st.sampled_from([0.0, 0.3]),
)
def test_same_travel_as_every_point_against_every_pose(
    seed: int, steering: float, steering_now: float, horizon: float, widen: float
) -> None:
    p = SafetyParams()
    path = path_poses(1.5, steering_now, steering, horizon, p)
    rng = np.random.default_rng(seed)
    # Points over the whole area, and points on the footprint's edges at sampled poses
    # (where a box test that dropped too much would show).
    px = rng.uniform(-2.0, 8.0, 300)
    py = rng.uniform(-5.0, 5.0, 300)
    i = rng.integers(0, path.x.size, 100)
    w = p.half_width + p.corridor_margin + widen
    lx = rng.choice([bumper_x(p), -p.rear_offset], 100)
    ly = rng.choice([w, -w], 100) * rng.uniform(0.0, 1.0, 100)
    c, s = np.cos(path.yaw[i]), np.sin(path.yaw[i])
    ex = path.x[i] + c * lx - s * ly
    ey = path.y[i] + s * lx + c * ly
    px, py = np.concatenate([px, ex]), np.concatenate([py, ey])
    got = first_contact(px, py, path, p, widen)
    want = dense_first_contact(px, py, path, p, widen)
    assert np.array_equal(got, want)
    assert np.isfinite(got).any()  # the edge points make some contact


@pytest.mark.parametrize("n", [0, 1])
def test_no_points_or_one(n: int) -> None:
    p = SafetyParams()
    path = path_poses(1.0, 0.0, 0.0, 2.0, p)
    px, py = np.full(n, 1.0), np.zeros(n)
    assert np.array_equal(first_contact(px, py, path, p), dense_first_contact(px, py, path, p))
