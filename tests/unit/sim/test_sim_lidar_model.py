"""The simulated VLP-16: firing timing, azimuths, geometry with the mount pose, flaws."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.sim.lidar_model import HOUR_US, LidarFlaws, MountPose, VLP16Model
from drivers.sim.world import World, load_world
from drivers.velodyne.models import VLP_16

CORRIDOR = World(
    "corridor",
    segments=np.array([[-50.0, -1.2, 50.0, -1.2], [-50.0, 1.2, 50.0, 1.2]]),
    wall_height=0.6,
)


def model(world: World = CORRIDOR, **kw: object) -> VLP16Model:
    kw.setdefault("flaws", LidarFlaws.ideal())
    return VLP16Model(world, pose=lambda t: (0.0, 0.0, 0.0), **kw)  # type: ignore[arg-type]


def test_packet_rate_and_azimuth_advance() -> None:
    m = model()
    assert m.period == pytest.approx(24 * 55.296e-6)
    assert m.packets_per_second == pytest.approx(753.5, abs=0.05)
    assert m.azimuth_per_packet_deg == pytest.approx(3600.0 * 24 * 55.296e-6)  # 4.78 deg
    pkts = m.packets_until(1.0)
    assert len(pkts) == 753  # packets complete within the first second
    t = np.array([p.t for p in pkts])
    np.testing.assert_allclose(np.diff(t), m.period, rtol=1e-9)
    az = np.array([p.azimuth_deg for p in pkts])
    # Block to block: 2 x 55.296 us of rotation = 0.398 deg; packet to packet: 4.78 deg.
    step_block = np.mod(np.diff(az, axis=1), 360.0)
    np.testing.assert_allclose(step_block, 3600.0 * 110.592e-6, rtol=1e-9)
    step_pkt = np.mod(np.diff(az[:, 0]), 360.0)
    np.testing.assert_allclose(step_pkt, m.azimuth_per_packet_deg, rtol=1e-9)
    # 600 RPM: ten rotations a second, 75.35 packets each.
    wraps = np.sum(np.diff(az[:, 0]) < 0)
    assert wraps == 9  # the 10th rotation is still under way at packet 752
    ts = np.array([p.timestamp_us for p in pkts])
    assert set(np.diff(ts).tolist()) <= {1327, 1328}
    assert all(p.t_send == pytest.approx(p.t + m.period) for p in pkts)  # no jitter


def test_records_are_cast_at_their_firing_times() -> None:
    m = model()
    block_az, ranges = m.measure(0, (0.0, 0.0, 0.0))
    assert block_az.shape == (12,) and ranges.shape == (12, 32)
    np.testing.assert_allclose(VLP_16.slot_time_s[0][:3] * 1e6, [0.0, 2.304, 4.608])
    assert VLP_16.slot_time_s[0][16] * 1e6 == pytest.approx(55.296)


def test_timestamps_wrap_at_the_top_of_the_hour() -> None:
    m = model(timestamp_offset_us=HOUR_US - 2000)
    a, b, c = (m.next_packet() for _ in range(3))
    assert a is not None and b is not None and c is not None
    assert a.timestamp_us == HOUR_US - 2000
    assert b.timestamp_us == HOUR_US - 2000 + 1327
    assert c.timestamp_us == (HOUR_US - 2000 + 2654) % HOUR_US


def expected_corridor_range(world_yaw: np.ndarray, sy: float, elev: float, h: float) -> np.ndarray:
    """Walls at y = +-1.2, 0.6 m high; sensor at y = sy, height h."""
    s = np.sin(world_yaw)
    with np.errstate(divide="ignore"):
        t = np.where(s > 0, (1.2 - sy) / s, np.where(s < 0, (-1.2 - sy) / s, np.inf))
    z = h + t * math.tan(elev)
    wall = np.where((z >= 0) & (z <= 0.6), t / math.cos(elev), np.inf)
    if elev < 0:
        floor = h / math.sin(-elev)
        wall = np.where(t / math.cos(elev) > floor, floor, wall)
    return wall


@pytest.mark.parametrize("mount_yaw", [0.0, 60.0, -90.0])
def test_mount_pose_and_azimuth_convention(mount_yaw: float) -> None:
    mount = MountPose(x=0.1, y=0.2, z=0.15, yaw_deg=mount_yaw)
    car_yaw = 0.3
    m = VLP16Model(
        CORRIDOR, pose=lambda t: (0.0, 0.0, car_yaw), mount=mount, flaws=LidarFlaws.ideal()
    )
    sy = 0.1 * math.sin(car_yaw) + 0.2 * math.cos(car_yaw)  # the walls run along x
    for i in range(0, 80, 7):  # spread over a rotation
        _az, ranges = m.measure(i, (0.0, 0.0, car_yaw))
        # Each firing sequence (16 records) is cast at its mean firing time.
        az_rec = np.repeat(m.rotor_azimuth_deg(m.packet_time(i) + m.sequence_time_s), 16)
        world_yaw = car_yaw + np.radians(mount_yaw - az_rec)
        elev = VLP_16.slot_elevation
        got = ranges.ravel()
        for k in range(384):
            exp = expected_corridor_range(np.array([world_yaw[k]]), sy, elev[k], 0.15)[0]
            if math.isinf(exp):
                assert math.isinf(got[k]) or got[k] > 99.0
            else:
                assert got[k] == pytest.approx(exp, rel=1e-9)


def test_sensor_front_with_the_lab_report_offset() -> None:
    # With the 60 deg mount yaw, the sensor azimuth pointing straight ahead of the car is
    # 60 deg (azimuth is clockwise, yaw counter-clockwise): in a closed room it sees the
    # wall ahead of the car.
    room = World("room", segments=np.array([[5.0, -5.0, 5.0, 5.0]]))
    m = VLP16Model(
        room,
        pose=lambda t: (0.0, 0.0, 0.0),
        mount=MountPose(x=0.0, y=0.0, z=0.15, yaw_deg=60.0),
        flaws=LidarFlaws.ideal(),
        start_azimuth_deg=60.0,
    )
    _az, ranges = m.measure(0, (0.0, 0.0, 0.0))
    laser_plus1 = 1  # laser id 1 is +1 deg, fired 2.304 us after the block's start
    assert ranges[0, laser_plus1] == pytest.approx(5.0 / math.cos(math.radians(1.0)), rel=1e-4)


def flaw_model(**flaws: object) -> VLP16Model:
    """The hallway loop at its start, with only the given flaws switched on."""
    return VLP16Model(
        load_world("hallway_loop"),
        pose=lambda t: (2.0, 0.0, 0.0),
        flaws=dict_flaws(**flaws),
        seed=7,
    )


def test_dropout_rate() -> None:
    ideal = flaw_model()
    flawed = flaw_model(dropout=0.2)
    n_ret = n_kept = 0
    for _ in range(300):
        a, b = ideal.next_packet(), flawed.next_packet()
        assert a is not None and b is not None
        returns = a.distance_m > 0
        n_ret += int(returns.sum())
        n_kept += int((b.distance_m[returns] > 0).sum())
    assert n_kept / n_ret == pytest.approx(0.8, abs=0.01)  # 300 x ~330 returns


def test_noise_sigma_and_min_range() -> None:
    ideal = flaw_model()
    noisy = flaw_model(noise_sigma=0.01, min_range=0.4)
    diffs = []
    for _ in range(100):
        a, b = ideal.next_packet(), noisy.next_packet()
        assert a is not None and b is not None
        both = (a.distance_m > 0.5) & (b.distance_m > 0)
        diffs.append((b.distance_m - a.distance_m)[both])
        assert not np.any((b.distance_m > 0) & (b.distance_m < 0.4))
    d = np.concatenate(diffs)
    assert d.std() == pytest.approx(0.01, rel=0.05)
    assert abs(d.mean()) < 0.001


def test_no_return_below_min_range() -> None:
    near = World("near", segments=np.array([[0.35, -5.0, 0.35, 5.0]]))
    m = VLP16Model(
        near,
        pose=lambda t: (0.0, 0.0, 0.0),
        mount=MountPose(x=0.0, y=0.0, z=0.15, yaw_deg=0.0),
        flaws=dict_flaws(min_range=0.4),
        start_azimuth_deg=0.0,
    )
    pkt = m.next_packet()
    assert pkt is not None
    _az, exact = m.measure(0, (0.0, 0.0, 0.0))
    assert np.any(exact < 0.4)  # the wall is there ...
    assert np.all(pkt.distance_m[exact < 0.4] == 0.0)  # ... but too near to be seen


def dict_flaws(**kw: object) -> LidarFlaws:
    base: dict[str, object] = dict(
        min_range=0.0,
        dropout=0.0,
        noise_sigma=0.0,
        jitter=0.0,
        burst_probability=0.0,
        loss_probability=0.0,
    )
    base.update(kw)
    return LidarFlaws(**base)  # type: ignore[arg-type]


def test_lost_packets_rate_and_continuity() -> None:
    m = flaw_model(loss_probability=0.05)
    pkts = m.packets_until(4.0)
    total = m.next_index
    assert m.lost + len(pkts) == total
    assert m.lost / total == pytest.approx(0.05, abs=0.012)
    idx = np.array([p.index for p in pkts])
    assert np.all(np.diff(idx) >= 1) and np.any(np.diff(idx) > 1)
    # The timestamps of the packets after a loss still follow the rotor.
    ts = np.array([p.timestamp_us for p in pkts])
    np.testing.assert_allclose(np.diff(ts), np.diff(idx) * 1327.104, atol=1.0)


def test_jitter_and_bursts_keep_send_times_ordered() -> None:
    m = flaw_model(jitter=0.0005, burst_probability=0.02, burst_packets=(5, 5))
    pkts = m.packets_until(3.0)
    t_send = np.array([p.t_send for p in pkts])
    nominal = np.array([p.t + m.period for p in pkts])
    assert np.all(np.diff(t_send) >= 0)
    assert np.all(t_send >= nominal - 1e-12)
    # Bursts: runs of packets released together (identical send times).
    same = np.diff(t_send) == 0
    assert same.sum() >= 4 * 10
    delay = t_send - nominal
    assert np.median(delay) == pytest.approx(0.0005 * 0.674, rel=0.25)  # half-normal


def test_same_seed_same_packets() -> None:
    a = VLP16Model(CORRIDOR, pose=lambda t: (0.0, 0.0, 0.0), seed=3)
    b = VLP16Model(CORRIDOR, pose=lambda t: (0.0, 0.0, 0.0), seed=3)
    for _ in range(50):
        pa, pb = a.next_packet(), b.next_packet()
        assert (pa is None) == (pb is None)
        if pa is not None and pb is not None:
            assert np.array_equal(pa.distance_m, pb.distance_m)
            assert pa.t_send == pb.t_send


def test_default_flaws_give_a_realistic_zero_fraction() -> None:
    m = VLP16Model(load_world("hallway_loop"), pose=lambda t: (2.0, 0.0, 0.0), seed=1)
    zeros = [float((p.distance_m == 0).mean()) for p in m.packets_until(0.2)]
    # Random dropouts (0.2) plus the upper rings passing over the 0.6 m walls.
    assert 0.2 < np.mean(zeros) < 0.6


def test_pose_is_required() -> None:
    m = VLP16Model(CORRIDOR)
    with pytest.raises(ValueError, match="pose"):
        m.next_packet()
    assert m.next_index == 0  # nothing consumed
    m.next_packet((0.0, 0.0, 0.0))
    assert m.next_index == 1


def test_skip_until_drops_without_casting() -> None:
    m = model()
    n = m.skip_until(0.1)
    assert n == m.next_index == 75 and m.lost == 75
    pkt = m.next_packet()
    assert pkt is not None and pkt.index == 75
