"""``VLP16Model.next_packets``: a batch is the packets ``next_packet`` would make, as arrays."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from drivers.sim.lidar_model import LidarFlaws, PacketBatch, VLP16Model
from drivers.sim.obstacles import Obstacle
from drivers.sim.world import load_world

WORLD = load_world("open_room").with_obstacles(
    [Obstacle(radius=0.3, height=1.7, path=[(0.0, -1.0, 1.0), (2.0, 1.0, 1.0)])]
)
POSE = (0.3, -0.4, 0.7)


def test_ideal_batch_equals_per_packet_measurements() -> None:
    batch_model = VLP16Model(WORLD, flaws=LidarFlaws.ideal(), start_azimuth_deg=12.0)
    twin = VLP16Model(WORLD, flaws=LidarFlaws.ideal(), start_azimuth_deg=12.0)
    batch = batch_model.next_packets(20, POSE, t_obstacles=0.5)
    assert len(batch) == 20 and batch_model.next_index == 20 and batch_model.sent == 20
    for i in range(20):
        block_az, ranges = twin.measure(i, POSE, 0.5)
        exact = np.where(np.isfinite(ranges), ranges, 0.0)
        np.testing.assert_array_equal(batch.distance_m[i], exact)
        np.testing.assert_array_equal(batch.azimuth_deg[i], block_az)
        pkt = twin.next_packet(POSE)
        assert pkt is not None
        assert batch.timestamp_us[i] == pkt.timestamp_us
        assert batch.t_send[i] == pytest.approx(twin.nominal_send_time(i))
    assert (batch.distance_m > 0.0).mean() > 0.3  # the room and the floor return


def test_pose_callable_is_taken_at_the_batch_mid_time() -> None:
    seen: list[float] = []

    def pose(t: float) -> tuple[float, float, float]:
        seen.append(t)
        return POSE

    m = VLP16Model(WORLD, pose=pose, flaws=LidarFlaws.ideal())
    m.next_packets(4)
    m.next_packets(4)
    assert seen == [
        pytest.approx(0.5 * (m.packet_time(0) + m.nominal_send_time(3))),
        pytest.approx(0.5 * (m.packet_time(4) + m.nominal_send_time(7))),
    ]
    with pytest.raises(ValueError, match="no pose"):
        VLP16Model(WORLD).next_packets(2)
    assert len(m.next_packets(0)) == 0


def test_batch_flaws_have_the_configured_rates() -> None:
    flaws = dataclasses.replace(
        LidarFlaws(), min_range=0.0, dropout=0.25, noise_sigma=0.02, loss_probability=0.1
    )
    m = VLP16Model(WORLD, flaws=flaws, seed=3)
    exact_model = VLP16Model(WORLD, flaws=LidarFlaws.ideal())
    batches = [m.next_packets(16, POSE, t_obstacles=0.0) for _ in range(40)]
    assert m.sent + m.lost == 640 and m.next_index == 640
    assert 0.06 < m.lost / 640 < 0.14
    batch = batches[0]
    for b in batches[1:]:
        batch = batch.concat(b)
    assert len(batch) == m.sent
    # Kept packets keep their own timestamps: recover each one's index from it.
    idx = np.round(batch.timestamp_us / (m.period * 1e6)).astype(int)
    assert np.all(np.diff(idx) > 0) and idx[-1] < 640
    exact = np.stack([exact_model.measure(int(i), POSE, 0.0)[1] for i in idx])
    returns = np.isfinite(exact)
    kept = batch.distance_m > 0.0
    assert not np.any(kept & ~returns)  # no return where nothing is hit
    assert kept[returns].mean() == pytest.approx(0.75, abs=0.01)
    err = batch.distance_m[kept] - exact[kept]
    assert abs(float(err.mean())) < 0.001
    assert float(err.std()) == pytest.approx(0.02, rel=0.03)


def test_batch_send_times_with_jitter_and_bursts() -> None:
    flaws = dataclasses.replace(
        LidarFlaws.ideal(), jitter=0.0005, burst_probability=0.05, burst_packets=(3, 6)
    )
    m = VLP16Model(WORLD, flaws=flaws, seed=5)
    batch = PacketBatch.empty()
    for _ in range(30):
        batch = batch.concat(m.next_packets(16, POSE))
    nominal = np.array([m.nominal_send_time(i) for i in range(480)])
    assert np.all(np.diff(batch.t_send) >= 0.0)
    assert np.all(batch.t_send >= nominal - 1e-12)
    # Bursts hold packets until the last of their group is complete: several periods late.
    late = batch.t_send - nominal
    assert np.sum(late > 2.0 * m.period) >= 10
    first, rest = batch.split(float(nominal[100]))
    assert len(first) + len(rest) == 480 and np.all(first.t_send <= nominal[100])
    assert math.isclose(rest.t_send[0], batch.t_send[len(first)])
