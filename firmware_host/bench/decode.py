"""Decode throughput: Velodyne packets -> 2-D scans, ours and velodyne-decoder's, same packets.

The packets are the real VLP-16 captures in ``tests/data/velodyne`` (read with
``drivers.velodyne.pcap.read_pcap``); where those are absent, packets of the simulated
VLP-16 in ``hallway_loop`` encoded by ``drivers.velodyne.codec.encode_packet``
(:attr:`PacketSet.source` says which).

Ours is the runtime's hot path: ``make_assembler(cfg, ControlStack(cfg).sectors)`` with
the shipped sim config (band scan, 0.25° bins, the follower and safety sectors), i.e.
decode, projection to the robot frame, binning and the rotation and sector scans. It is
fed in batches of one rotation's packets (``decode_pkts_per_s``) and one packet per call
(``decode_pkts_per_s_per_packet``, what the runtime's LIDAR task does: one ``feed`` per
datagram). velodyne-decoder (C++) produces 3-D point clouds from the same packets: its
per-packet ``StreamDecoder`` and its ``ScanDecoder`` on the same rotation-sized batches
(``PacketVector`` built outside the timing, which favours the baseline); the faster is
the baseline. Passes of ours and of the baseline alternate, so both see the same
neighbours on a shared machine, and each figure is the median pass.

Like with like (``decode_3d_pkts_per_s``): our codec alone (``VelodyneDecoder.decode_many``)
turning the same rotation-sized batches into 3-D points (x, y, z, intensity, ring, time
per record), the work velodyne-decoder does, without the runtime's projection and scans.

One capture writes product byte 0x21 (VLP-16 firmware before 3.0.29); velodyne-decoder
refuses it with a VLP-16 model configured, so that byte is set to VLP-16's 0x22 in memory,
for both decoders.
"""

from __future__ import annotations

import math
import statistics
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from drivers.velodyne.models import DATA_PACKET_SIZE, get_model
from firmware_host.config import Config, default_sim_config

VLP16_PRODUCT_ID = 0x22
VELODYNE_DATA_PORT = 2368


@dataclass
class PacketSet:
    """Packets to decode: one list per capture (each has its own sensor clock)."""

    segments: list[list[bytes]]
    source: str  # "captures" or "simulated"
    files: list[str] = field(default_factory=list)

    @property
    def count(self) -> int:
        """Packets in one pass over every segment."""
        return sum(len(s) for s in self.segments)

    def describe(self) -> str:
        """One line for the output."""
        if self.source == "captures":
            return f"{self.count} packets from real captures: {', '.join(self.files)}"
        return f"{self.count} encoded packets of the simulated VLP-16 (no capture found)"


def default_captures_dir() -> Path:
    """``tests/data/velodyne`` of this checkout."""
    return Path(__file__).resolve().parents[2] / "tests" / "data" / "velodyne"


def _is_vlp16(payload: bytes) -> bool:
    # 0x22 = VLP-16; 0x21 is HDL-32E, or a VLP-16 before firmware 3.0.29. Both VLP-16
    # captures are named so; the HDL-32E ones are left out (the car has a VLP-16).
    return payload[1205] in (0x21, 0x22)


def load_packets(captures: Path | None = None) -> PacketSet:
    """The VLP-16 data packets of the captures, or simulated ones when there are none."""
    from drivers.velodyne.pcap import PcapError, read_pcap

    base = captures if captures is not None else default_captures_dir()
    segments: list[list[bytes]] = []
    files: list[str] = []
    paths = sorted(base.glob("*.pcap")) if base.is_dir() else []
    for path in paths:
        name = path.name.lower()
        if "vlp16" not in name and "vlp-16" not in name:
            continue
        try:
            pkts = [
                r.payload[:1205] + bytes([VLP16_PRODUCT_ID])
                for r in read_pcap(path)
                if r.dst_port == VELODYNE_DATA_PORT
                and len(r.payload) == DATA_PACKET_SIZE
                and _is_vlp16(r.payload)
            ]
        except (OSError, PcapError):
            continue
        if pkts:
            segments.append(pkts)
            files.append(path.name)
    if segments:
        return PacketSet(segments, "captures", files)
    return PacketSet([simulated_packets()], "simulated")


def simulated_packets(seconds: float = 2.0) -> list[bytes]:
    """``seconds`` of the simulated VLP-16 in ``hallway_loop``, encoded."""
    from drivers.sim.lidar_model import VLP16Model
    from drivers.sim.world import load_world
    from drivers.velodyne.codec import encode_packet

    world = load_world("hallway_loop")
    start = world.start
    model = VLP16Model(world, pose=lambda _t: (start.x, start.y, start.yaw), seed=1)
    return [
        encode_packet(p.azimuth_deg, p.distance_m, timestamp_us=p.timestamp_us)
        for p in model.packets_until(seconds)
    ]


def packets_per_rotation(cfg: Config, rpm: float = 600.0) -> int:
    """VLP-16 packets in one rotation at ``rpm`` (75 at 600 RPM)."""
    spec = get_model(cfg.lidar.model if cfg.lidar.model != "auto" else "VLP-16")
    return max(1, round(60.0 / rpm / spec.packet_duration_s()))


# ---------------------------------------------------------------------- one pass each


def _period() -> float:
    return get_model("VLP-16").packet_duration_s()


def project_pass(cfg: Config, packets: PacketSet, batch: int) -> float:
    """Seconds to feed every packet through a fresh runtime assembler, ``batch`` per call."""
    from firmware_host.control_stack import ControlStack
    from firmware_host.wiring import make_assembler

    sectors = ControlStack(cfg).sectors
    period = _period()
    elapsed = 0.0
    scans = 0
    for seg in packets.segments:
        asm = make_assembler(cfg, sectors)
        times = np.arange(len(seg), dtype=np.float64) * period + 1.0
        if batch == 1:
            t0 = time.perf_counter()
            for p, t in zip(seg, times.tolist(), strict=True):
                scans += len(asm.feed(p, t))
            elapsed += time.perf_counter() - t0
        else:
            chunks = [(seg[i : i + batch], times[i : i + batch]) for i in range(0, len(seg), batch)]
            t0 = time.perf_counter()
            for ps, ts in chunks:
                scans += len(asm.feed(ps, ts))
            elapsed += time.perf_counter() - t0
    if scans == 0:
        raise RuntimeError("the assembler produced no scan from the benchmark packets")
    return elapsed


def points_3d_pass(packets: PacketSet, batch: int) -> float:
    """Seconds for our codec to turn every packet into 3-D points, ``batch`` per call."""
    from drivers.velodyne.codec import VelodyneDecoder

    dec = VelodyneDecoder("VLP-16")
    buffers = [
        (b"".join(seg[i : i + batch]), len(seg[i : i + batch]))
        for seg in packets.segments
        for i in range(0, len(seg), batch)
    ]
    points = 0
    t0 = time.perf_counter()
    for buf, n in buffers:
        points += int(np.count_nonzero(dec.decode_many(buf, n).valid))
    elapsed = time.perf_counter() - t0
    if points == 0:
        raise RuntimeError("the codec produced no point from the benchmark packets")
    return elapsed


def velodyne_decoder_passes(
    packets: PacketSet, batch: int
) -> tuple[dict[str, Callable[[], float]], str | None]:
    """velodyne-decoder's two paths as pass functions, or ``({}, reason)``."""
    try:
        import velodyne_decoder as vd
    except ImportError as exc:
        return (
            {},
            f"velodyne-decoder is not installed ({exc}); pip install 'racecar-runtime[bench]'",
        )
    cfg = vd.Config(model=vd.Model.VLP16)
    period = _period()

    def stream_pass() -> float:
        elapsed = 0.0
        for seg in packets.segments:
            dec = vd.StreamDecoder(cfg)
            stamps = (np.arange(len(seg)) * period + 1.0).tolist()
            t0 = time.perf_counter()
            for p, t in zip(seg, stamps, strict=True):
                dec.decode(t, p)
            dec.finish()
            elapsed += time.perf_counter() - t0
        return elapsed

    vectors = [
        [
            vd.PacketVector(
                [
                    vd.VelodynePacket(1.0 + (i + k) * period, p)
                    for k, p in enumerate(seg[i : i + batch])
                ]
            )
            for i in range(0, len(seg), batch)
        ]
        for seg in packets.segments
    ]

    def scan_pass() -> float:
        elapsed = 0.0
        for seg_vectors in vectors:
            dec = vd.ScanDecoder(cfg)
            t0 = time.perf_counter()
            for v in seg_vectors:
                dec.decode(v)
            elapsed += time.perf_counter() - t0
        return elapsed

    try:
        stream_pass()  # warm up, and fail here rather than in the timed loop
        scan_pass()
    except (RuntimeError, ValueError) as exc:
        return {}, f"velodyne-decoder failed on these packets: {exc}"
    return {"stream": stream_pass, "scan": scan_pass}, None


def _median_rate(count: int, times: Sequence[float]) -> float:
    return count / statistics.median(times)


def bench_decode(
    seconds: float, captures: Path | None = None, cfg: Config | None = None
) -> dict[str, Any]:
    """The decode figures; ``seconds`` is the time budget for all the timed passes.

    Returns the issue's keys plus ``decode_batch_packets``, ``velodyne_decoder_paths``
    (both paths' rates), ``decode_packets`` (what was decoded) and, for a null, ``reasons``.
    """
    cfg = cfg if cfg is not None else default_sim_config()
    packets = load_packets(captures)
    batch = packets_per_rotation(cfg)
    passes: dict[str, Callable[[], float]] = {
        "batched": lambda: project_pass(cfg, packets, batch),
        "per_packet": lambda: project_pass(cfg, packets, 1),
        "points_3d": lambda: points_3d_pass(packets, batch),
    }
    theirs, reason = velodyne_decoder_passes(packets, batch)
    passes.update({f"vd_{k}": v for k, v in theirs.items()})
    for run in passes.values():
        run()  # warm-up: imports, numpy caches, first-call costs
    times: dict[str, list[float]] = {k: [] for k in passes}
    deadline = time.perf_counter() + seconds
    rounds = 0
    # Interleave the paths so every one sees the same machine load; at least 3 rounds.
    while rounds < 3 or time.perf_counter() < deadline:
        for k, run in passes.items():
            times[k].append(run())
        rounds += 1
        if rounds >= 200:
            break
    n = packets.count
    ours = _median_rate(n, times["batched"])
    result: dict[str, Any] = {
        "decode_pkts_per_s": round(ours, 1),
        "decode_pkts_per_s_per_packet": round(_median_rate(n, times["per_packet"]), 1),
        "decode_3d_pkts_per_s": round(_median_rate(n, times["points_3d"]), 1),
        "decode_batch_packets": batch,
        "decode_packets": packets.describe(),
        "decode_packets_source": packets.source,
        "decode_rounds": rounds,
        "reasons": {},
    }
    if theirs:
        paths = {k: round(_median_rate(n, times[f"vd_{k}"]), 1) for k in theirs}
        best = max(paths.values())
        result["velodyne_decoder_pkts_per_s"] = best
        result["velodyne_decoder_paths"] = paths
        result["decode_ratio_vs_velodyne_decoder"] = (
            round(ours / best, 3) if best > 0 and math.isfinite(best) else None
        )
        scan = paths.get("scan")  # the same batches, to 3-D points
        result["decode_3d_ratio_vs_velodyne_decoder"] = (
            round(result["decode_3d_pkts_per_s"] / scan, 3) if scan else None
        )
    else:
        result["velodyne_decoder_pkts_per_s"] = None
        result["velodyne_decoder_paths"] = None
        result["decode_ratio_vs_velodyne_decoder"] = None
        result["decode_3d_ratio_vs_velodyne_decoder"] = None
        result["reasons"] = {
            "decode_3d_ratio_vs_velodyne_decoder": "no baseline: " + str(reason),
            "velodyne_decoder_pkts_per_s": reason,
            "velodyne_decoder_paths": reason,
            "decode_ratio_vs_velodyne_decoder": "no baseline: " + str(reason),
        }
    return result
