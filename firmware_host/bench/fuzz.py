"""Decoder fuzzing: random bytes, truncations and flipped bytes must raise nothing but
``VelodyneDecodeError`` (Velodyne) and never raise at all (VESC ``Unframer``).

``racecar bench --fuzz 100000`` runs it at scale; the unit tests run a few thousand of
the same cases.
"""

from __future__ import annotations

import contextlib
import traceback
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np

from drivers.velodyne.assembly import RotationAssembler
from drivers.velodyne.codec import (
    ReturnMode,
    VelodyneDecodeError,
    decode_packet,
    decode_packets,
    encode_packet,
)
from drivers.vesc.protocol import Unframer, encode_set_rpm, frame


def base_packets(seed: int = 0) -> list[bytes]:
    """Valid packets to mutate: VLP-16 single return and HDL-32E dual return."""
    rng = np.random.default_rng(seed)
    out = []
    cases: tuple[tuple[str, ReturnMode, int], ...] = (
        ("VLP-16", "strongest", 8),
        ("HDL-32E", "dual", 4),
    )
    for model, mode, n in cases:
        for i in range(n):
            az = (np.arange(12) * 0.4 + i * 4.8) % 360.0
            dist = rng.uniform(0.5, 20.0, (12, 32)) * (rng.random((12, 32)) > 0.2)
            out.append(
                encode_packet(az, dist, timestamp_us=1000 + 1327 * i, model=model, return_mode=mode)
            )
    return out


def fuzz_cases(n: int, seed: int = 0, bases: Sequence[bytes] | None = None) -> Iterator[bytes]:
    """``n`` payloads: noise of any size, truncated, extended and byte-flipped packets."""
    rng = np.random.default_rng(seed)
    bases = list(bases) if bases is not None else base_packets(seed)
    for i in range(n):
        kind = i % 5
        base = bytearray(bases[int(rng.integers(len(bases)))])
        if kind == 0:
            size = int(
                rng.choice([0, 1, 511, 512, 1205, 1206, 1207, 2412, int(rng.integers(3000))])
            )
            yield rng.bytes(size)
        elif kind == 1:
            yield bytes(base[: int(rng.integers(0, 1206))])
        elif kind == 2:  # flip a few random bytes (flags, azimuths, mode, product...)
            for _ in range(int(rng.integers(1, 8))):
                base[int(rng.integers(1206))] = int(rng.integers(256))
            yield bytes(base)
        elif kind == 3:  # valid framing, random content (azimuths, bytes 1204/1205)
            noise = bytearray(rng.bytes(1206))
            for b in range(12):
                noise[b * 100 : b * 100 + 2] = b"\xff\xee"
            yield bytes(noise)
        else:
            yield bytes(base) + rng.bytes(int(rng.integers(1, 10)))


@dataclass
class FuzzResult:
    """What a fuzz run saw. ``escaped`` holds every exception that was not allowed."""

    cases: int = 0
    decoded: int = 0
    rejected: int = 0
    vesc_frames: int = 0
    escaped: list[str] = field(default_factory=list)


def run_fuzz(n: int, seed: int = 0) -> FuzzResult:
    """Feed ``n`` cases to ``decode_packet`` (three models), ``decode_packets``, the
    assembler, and the VESC ``Unframer`` (with a valid frame buried in each)."""
    res = FuzzResult()
    rng = np.random.default_rng(seed + 1)
    asm = RotationAssembler(model="VLP-16")
    unframer = Unframer()
    valid = frame(encode_set_rpm(1000))
    batch: list[bytes] = []
    for i, payload in enumerate(fuzz_cases(n, seed)):
        res.cases += 1
        try:
            for model in (None, "VLP-16", "VLP-32C"):
                try:
                    decode_packet(payload, model=model)
                    res.decoded += 1
                except VelodyneDecodeError:
                    res.rejected += 1
            batch.append(payload)
            if len(batch) == 4:
                chunk = b"".join(batch)
                with contextlib.suppress(VelodyneDecodeError):
                    decode_packets(chunk, int(rng.integers(0, 5)), skip_invalid=bool(i % 2))
                asm.feed(batch, float(i) * 1e-3)  # invalid packets are counted, not raised
                batch = []
            cut = int(rng.integers(0, len(payload) + 1))
            res.vesc_frames += len(unframer.feed(payload[:cut] + valid + payload[cut:]))
        except Exception:
            res.escaped.append(traceback.format_exc(limit=3))
    return res
