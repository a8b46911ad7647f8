"""Reading recordings back: the raw packets for replay, the commands, a summary.

``path`` is one of:

- an ``.mcap`` file: that file only;
- a directory: every ``.mcap`` file in it, which must all belong to one recording (the
  rotated files ``racecar-<start>-000.mcap``, ``-001``, ...);
- a recording's name without the index, ``recordings/racecar-20261212T164100Z``: its
  rotated files, in order.

Files are read linearly, in the order the messages were logged, so a file that lost its
end (the process was killed with SIGKILL, or the power went) is read up to its last
complete chunk; :func:`summarize_recording` reports such files as ``truncated``.

Needs the ``mcap`` package (the ``viz`` extra), not foxglove-sdk or protobuf: the packet
message is decoded here by hand.
"""

from __future__ import annotations

import json
import os
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, NamedTuple

from firmware_host.recording.channels import (
    PACKET_SCHEMA_NAME,
    RECORDING_METADATA,
    TOPIC_OUTPUT,
    TOPIC_PACKETS,
    VIZ_INSTALL_HINT,
    VizUnavailableError,
    session_of,
)


class RecordedPacket(NamedTuple):
    """One raw Velodyne payload and its arrival time (process clock, s)."""

    t: float
    payload: bytes


class RecordedOutput(NamedTuple):
    """One arbiter output: the command sent and the input that won."""

    t: float
    speed: float
    steering: float
    active: str | None


def _mcap() -> Any:
    try:
        import mcap.exceptions
        import mcap.reader
        import mcap.records
        import mcap.stream_reader
    except ImportError as exc:
        raise VizUnavailableError(
            f"reading recordings needs the 'viz' extra: {VIZ_INSTALL_HINT} (no module mcap)"
        ) from exc
    return mcap


# --------------------------------------------------------------------------- files


def recording_files(path: str | os.PathLike[str]) -> list[Path]:
    """The files of one recording, in order (see the module doc for what ``path`` may be)."""
    p = Path(path)
    if p.is_file():
        return [p]
    if p.is_dir():
        files = sorted(p.glob("*.mcap"))
        if not files:
            raise FileNotFoundError(f"no .mcap files in {p}")
        sessions = sorted({(session_of(f) or (f.stem, 0))[0] for f in files})
        if len(sessions) > 1:
            raise ValueError(
                f"{p} holds {len(sessions)} recordings ({', '.join(sessions)}): pass one file,"
                f" or a recording's name such as {p / sessions[-1]}"
            )
        return sorted(files, key=lambda f: (session_of(f) or (f.stem, 0))[1])
    files = [
        f for f in p.parent.glob(f"{p.name}-*.mcap") if (s := session_of(f)) and s[0] == p.name
    ]
    if not files:
        raise FileNotFoundError(
            f"no recording at {p} (neither a file, a directory nor {p}-NNN.mcap)"
        )
    return sorted(files, key=lambda f: (session_of(f) or (f.stem, 0))[1])


@dataclass
class _FileState:
    truncated: bool = False


def _iter_file(
    f: IO[bytes], topics: Iterable[str] | None, state: _FileState
) -> Iterator[tuple[Any, Any, Any]]:
    mcap = _mcap()
    reader = mcap.reader.NonSeekingReader(f, record_size_limit=None)
    try:
        yield from reader.iter_messages(topics=topics, log_time_order=False)
    except mcap.exceptions.EndOfFile:
        state.truncated = True


def iter_messages(
    path: str | os.PathLike[str], topics: Iterable[str] | None = None
) -> Iterator[tuple[Path, Any, Any, Any]]:
    """``(file, schema, channel, message)`` for every message, in logged order.

    ``schema``, ``channel`` and ``message`` are the ``mcap`` package's records.
    """
    wanted = list(topics) if topics is not None else None
    for file in recording_files(path):
        with open(file, "rb") as f:
            for schema, channel, message in _iter_file(f, wanted, _FileState()):
                yield file, schema, channel, message


# --------------------------------------------------------------------------- packets


def _read_varint(data: bytes, i: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        b = data[i]
        i += 1
        value |= (b & 0x7F) << shift
        if b < 0x80:
            return value, i
        shift += 7


def decode_packet(data: bytes) -> tuple[float, int, bytes]:
    """Decode one ``racecar.VelodynePacket``: ``(receive_time, seq, payload)``."""
    t, seq, payload = 0.0, 0, b""
    i, n = 0, len(data)
    try:
        while i < n:
            key, i = _read_varint(data, i)
            number, wire = key >> 3, key & 7
            if wire == 1:  # fixed64
                if number == 1:
                    (t,) = struct.unpack_from("<d", data, i)
                elif number == 2:
                    (seq,) = struct.unpack_from("<Q", data, i)
                i += 8
            elif wire == 2:
                length, i = _read_varint(data, i)
                if i + length > n:
                    raise ValueError("field runs past the end")
                if number == 3:
                    payload = data[i : i + length]
                i += length
            elif wire == 0:
                _, i = _read_varint(data, i)
            elif wire == 5:
                i += 4
            else:
                raise ValueError(f"wire type {wire}")
    except (IndexError, struct.error) as exc:
        raise ValueError(f"truncated {PACKET_SCHEMA_NAME}") from exc
    except ValueError as exc:
        raise ValueError(f"bad {PACKET_SCHEMA_NAME}: {exc}") from exc
    return t, seq, payload


def read_recorded_packets(path: str | os.PathLike[str]) -> Iterator[RecordedPacket]:
    """The raw Velodyne packets, in arrival order, from one recording.

    Raises ``ValueError`` (on the first ``next``) when the recording has no packets
    (recorded with ``raw_packets = false``).
    """
    found = False
    for _, _, _, message in iter_messages(path, [TOPIC_PACKETS]):
        found = True
        t, _, payload = decode_packet(message.data)
        yield RecordedPacket(t, payload)
    if not found:
        raise ValueError(
            f"{path}: no {TOPIC_PACKETS} messages (was it recorded with raw_packets = false?)"
        )


def read_recorded_packets_with_seq(
    path: str | os.PathLike[str],
) -> Iterator[tuple[float, int, bytes]]:
    """Like :func:`read_recorded_packets`, with each packet's sequence number."""
    for _, _, _, message in iter_messages(path, [TOPIC_PACKETS]):
        yield decode_packet(message.data)


# --------------------------------------------------------------------------- JSON


def read_json(path: str | os.PathLike[str], topic: str) -> Iterator[dict[str, Any]]:
    """The decoded messages of one JSON topic, in logged order."""
    for _, _, channel, message in iter_messages(path, [topic]):
        if channel.message_encoding != "json":
            raise ValueError(f"{topic} is {channel.message_encoding}, not JSON")
        body = json.loads(message.data)
        if isinstance(body, dict):
            yield body


def read_recorded_outputs(path: str | os.PathLike[str]) -> Iterator[RecordedOutput]:
    """The ``/arbiter/output`` messages: what the car was commanded, and by whom."""
    for body in read_json(path, TOPIC_OUTPUT):
        active = body.get("active")
        yield RecordedOutput(
            float(body["t"]),
            float(body["speed"]),
            float(body["steering"]),
            None if active is None else str(active),
        )


# --------------------------------------------------------------------------- summary


@dataclass
class ChannelSummary:
    """One topic of a recording."""

    topic: str
    count: int
    message_encoding: str
    schema_name: str | None
    schema_encoding: str | None


@dataclass
class RecordingSummary:
    """What a recording holds: its files, channels and counts, time span and metadata."""

    files: list[Path]
    channels: dict[str, ChannelSummary] = field(default_factory=dict)
    start_ns: int | None = None
    end_ns: int | None = None
    truncated: list[Path] = field(default_factory=list)
    metadata: list[dict[str, str]] = field(default_factory=list)

    @property
    def counts(self) -> dict[str, int]:
        """Messages per topic."""
        return {topic: c.count for topic, c in self.channels.items()}

    @property
    def duration(self) -> float:
        """Seconds from the first to the last message."""
        if self.start_ns is None or self.end_ns is None:
            return 0.0
        return (self.end_ns - self.start_ns) / 1e9

    def to_dict(self) -> dict[str, Any]:
        """A JSON-able form (for a CLI)."""
        return {
            "files": [str(f) for f in self.files],
            "truncated": [str(f) for f in self.truncated],
            "start_ns": self.start_ns,
            "end_ns": self.end_ns,
            "duration_s": self.duration,
            "channels": {
                t: {
                    "count": c.count,
                    "message_encoding": c.message_encoding,
                    "schema": c.schema_name,
                    "schema_encoding": c.schema_encoding,
                }
                for t, c in sorted(self.channels.items())
            },
            "metadata": self.metadata,
        }


def _add(summary: RecordingSummary, schema: Any, channel: Any, count: int) -> None:
    c = summary.channels.get(channel.topic)
    if c is None:
        summary.channels[channel.topic] = ChannelSummary(
            topic=channel.topic,
            count=count,
            message_encoding=channel.message_encoding,
            schema_name=schema.name if schema is not None else None,
            schema_encoding=schema.encoding if schema is not None else None,
        )
    else:
        c.count += count


def _span(summary: RecordingSummary, start: int, end: int) -> None:
    summary.start_ns = start if summary.start_ns is None else min(summary.start_ns, start)
    summary.end_ns = end if summary.end_ns is None else max(summary.end_ns, end)


def summarize_recording(path: str | os.PathLike[str]) -> RecordingSummary:
    """Channels, message counts, schemas, time span and metadata of one recording.

    A complete file is summarised from its summary section; a truncated one is read
    through, and listed in ``truncated``.
    """
    mcap = _mcap()
    files = recording_files(path)
    summary = RecordingSummary(files=files)
    for file in files:
        with open(file, "rb") as f:
            try:
                reader = mcap.reader.SeekingReader(f)
                s = reader.get_summary()
                complete = s is not None and s.statistics is not None
            except Exception:  # any damage at the end: read the file through instead
                complete = False
            if complete:
                stats = s.statistics
                for cid, channel in s.channels.items():
                    schema = s.schemas.get(channel.schema_id)
                    _add(summary, schema, channel, stats.channel_message_counts.get(cid, 0))
                if stats.message_count:
                    _span(summary, stats.message_start_time, stats.message_end_time)
                summary.metadata.extend(
                    dict(m.metadata) for m in reader.iter_metadata() if m.name == RECORDING_METADATA
                )
                continue
            f.seek(0)
            state = _FileState()
            summary.truncated.append(file)
            for schema, channel, message in _iter_file(f, None, state):
                _add(summary, schema, channel, 1)
                _span(summary, message.log_time, message.log_time)
            f.seek(0)
            summary.metadata.extend(_metadata_linear(f))
    return summary


def _metadata_linear(f: IO[bytes], name: str = RECORDING_METADATA) -> list[dict[str, str]]:
    mcap = _mcap()
    out: list[dict[str, str]] = []
    try:
        for record in mcap.stream_reader.StreamReader(f, record_size_limit=None).records:
            if isinstance(record, mcap.records.Metadata) and record.name == name:
                out.append(dict(record.metadata))
    except mcap.exceptions.EndOfFile:
        pass
    return out


def read_metadata(path: str | os.PathLike[str], name: str) -> list[dict[str, str]]:
    """Every metadata record called ``name`` in one recording's files, in file order.

    A complete file is read through its summary's index; a truncated one linearly.
    """
    mcap = _mcap()
    out: list[dict[str, str]] = []
    for file in recording_files(path):
        with open(file, "rb") as f:
            try:
                reader = mcap.reader.SeekingReader(f)
                s = reader.get_summary()
                if s is None or s.statistics is None:
                    raise ValueError("no summary")
                out.extend(dict(m.metadata) for m in reader.iter_metadata() if m.name == name)
                continue
            except Exception:  # any damage at the end: read the file through instead
                f.seek(0)
            out.extend(_metadata_linear(f, name))
    return out
