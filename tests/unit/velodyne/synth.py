"""Synthetic Velodyne streams for the tests: a rotating sensor in a simple scene."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import numpy.typing as npt

from drivers.velodyne.assembly import MountPose
from drivers.velodyne.codec import encode_packets
from drivers.velodyne.models import ModelSpec, get_model

FloatArray = npt.NDArray[np.float64]
# scene(directions in the robot frame (m, 3)) -> distances (m,), 0 = no return
Scene = Callable[[FloatArray], FloatArray]


def wall_scene(y: float) -> Scene:
    """A plane y = const in the robot frame (sensor at the origin)."""

    def scene(v: FloatArray) -> FloatArray:
        with np.errstate(divide="ignore", invalid="ignore"):
            t = y / v[:, 1]
        return np.where((t > 0) & (t < 100.0), t, 0.0)

    return scene


def room_scene(radius: float) -> Scene:
    """Every ray hits at ``radius`` (a cylinder-ish room)."""

    def scene(v: FloatArray) -> FloatArray:
        return np.full(v.shape[0], radius)

    return scene


def stream(
    n_packets: int,
    *,
    model: str = "VLP-16",
    rpm: float = 600.0,
    start_deg: float = 0.0,
    t0_us: int = 1_000_000,
    scene: Scene | None = None,
    mount: MountPose | None = None,
    return_mode: str = "strongest",
) -> tuple[list[bytes], FloatArray]:
    """``n_packets`` consecutive encoded packets and their nominal emission times (s).

    Block azimuths follow the rotor at ``rpm``; distances come from ``scene`` (in
    the robot frame through ``mount``'s rotation), default a 5 m room.
    """
    spec: ModelSpec = get_model(model)
    dual = return_mode == "dual"
    period = spec.packet_duration_s(dual)
    deg_per_s = rpm * 6.0
    scene = scene if scene is not None else room_scene(5.0)
    rot = (mount if mount is not None else MountPose()).rotation()
    blocks = np.arange(12)
    block_idx = blocks // 2 if dual else blocks
    t_pkt = np.arange(n_packets) * period
    t_block = t_pkt[:, None] + block_idx[None, :] * spec.block_us * 1e-6
    az = np.mod(start_deg + deg_per_s * t_block, 360.0)
    az = np.round(az, 2) % 360.0
    # Directions of every record from its interpolated azimuth (no laser offsets
    # for the scene: the tests use models without them, or do not care).
    frac = spec.slot_gap_fraction.reshape(12, 32)
    step = deg_per_s * spec.block_us * 1e-6
    rec_az = np.radians(az[:, :, None] + step * frac[None])
    el = spec.slot_elevation.reshape(12, 32)[None]
    u = np.stack(
        [
            np.cos(el) * np.cos(rec_az),
            -np.cos(el) * np.sin(rec_az),
            np.sin(el) * np.ones_like(rec_az),
        ],
        axis=-1,
    ).reshape(-1, 3)
    v = u @ rot.T
    dist = scene(v).reshape(n_packets, 12, 32)
    intensity = np.full((n_packets, 12, 32), 50, dtype=np.uint8)
    ts = (t0_us + np.round(t_pkt * 1e6)).astype(np.int64) % 3_600_000_000
    buf = encode_packets(
        az,
        dist,
        intensity,
        timestamp_us=ts,
        model=spec,
        return_mode=return_mode,  # type: ignore[arg-type]
    )
    payloads = [buf[i * 1206 : (i + 1) * 1206] for i in range(n_packets)]
    return payloads, t_pkt + period  # a packet is sent after its last firing


def packets_per_rotation(model: str = "VLP-16", rpm: float = 600.0) -> float:
    """Nominal packets per rotation."""
    return get_model(model).packet_rate_hz() * 60.0 / rpm


__all__ = ["packets_per_rotation", "room_scene", "stream", "wall_scene"]
