"""Benchmark this computer: does it keep up with the car?

  racecar bench                      the full run (a few minutes)
  racecar bench --quick              a short run (under a minute; fewer samples)
  racecar bench --json bench.json    also write the figures as JSON
  racecar bench --cpu 1              also measure with the runtime pinned to CPU 1

Every figure is measured in this one command, against its baseline in the same
run, because shared machines are noisy: decode throughput next to
velodyne-decoder on the same packets (real captures, or simulated packets
where none are found); the scan -> VESC latency inside the runtime and the HIL
latency from the simulated lidar's send to the simulated VESC's read (runtime
here, simulated car in another process), with sector-triggered control and with
full rotations, with recording on and off; the output loop's lateness; the
runtime's CPU and peak RSS as its own process (``racecar run`` against
``racecar simcar``) at single (754 packets/s) and dual return (1508); the VESC
codec's cost per frame. The table shows each figure next to its goal. With
``--cpu N`` the latency and CPU runs are repeated with the runtime pinned to CPU N
(what the unit's ``CPUAffinity=`` does), and both are reported.
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any


@dataclass(frozen=True)
class Plan:
    """How long each part runs."""

    decode_s: float
    vesc_s: float
    warmup_s: float
    min_scans: int
    latency_min_s: float
    latency_max_s: float
    rotation_s: float
    recording_min_scans: int
    cpu_warmup_s: float
    cpu_window_s: float


FULL = Plan(
    decode_s=10.0,
    vesc_s=2.0,
    warmup_s=3.0,
    min_scans=1000,
    latency_min_s=30.0,
    latency_max_s=150.0,
    rotation_s=20.0,
    recording_min_scans=1000,
    cpu_warmup_s=3.0,
    cpu_window_s=20.0,
)
QUICK = Plan(
    decode_s=1.0,
    vesc_s=0.3,
    warmup_s=1.0,
    min_scans=0,
    latency_min_s=4.0,
    latency_max_s=4.0,
    rotation_s=2.5,
    recording_min_scans=0,
    cpu_warmup_s=1.0,
    cpu_window_s=2.5,
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register ``racecar bench``'s options."""
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument("--json", metavar="FILE", help="write the figures to FILE as JSON")
    parser.add_argument(
        "--quick",
        action="store_true",
        help="short runs (under a minute, fewer than 1000 scans); for smoke tests",
    )
    parser.add_argument(
        "--uvloop",
        action="store_true",
        help="also measure the latencies with uvloop as the event loop (needs uvloop)",
    )
    parser.add_argument(
        "--cpu",
        metavar="N",
        type=int,
        help="also run the latency and CPU measurements with the runtime pinned to CPU N "
        "(as the unit's CPUAffinity=); both are reported",
    )
    parser.add_argument(
        "--captures",
        metavar="DIR",
        type=Path,
        help="directory of Velodyne .pcap captures (default tests/data/velodyne)",
    )
    parser.add_argument(
        "--fuzz",
        metavar="N",
        type=int,
        help="instead of the benchmarks, fuzz the Velodyne and VESC decoders with N cases "
        "(e.g. 100000); exit 1 if anything but VelodyneDecodeError escapes",
    )
    parser.add_argument(
        "--workdir",
        metavar="DIR",
        type=Path,
        help="keep configs, logs and timing files here (default: a temporary directory)",
    )


class _Doc:
    """The figures being collected, with a reason for every null."""

    def __init__(self) -> None:
        self.figures: dict[str, Any] = {}
        self.reasons: dict[str, str] = {}
        self.notes: list[str] = []

    def put(self, key: str, value: Any, reason: str | None = None) -> None:
        self.figures[key] = value
        if value is None or (isinstance(value, dict) and any(v is None for v in value.values())):
            self.reasons[key] = reason or "not measured"


def _hist_or_null(h: dict[str, Any] | None, error: str | None) -> tuple[Any, str | None]:
    if h is None:
        return None, error or "no frames were timed"
    if h.get("n", 1) == 0:
        return h, error or "no samples in the run"
    return h, error


def run_fuzz_command(n: int) -> int:
    """``racecar bench --fuzz N``: print the counts and any escaped exception."""
    import structlog

    from firmware_host.bench.fuzz import run_fuzz
    from firmware_host.logs import configure_logging

    # The decoders log each kind of garbage once a second; the counts below say it all.
    configure_logging("error", "console", stream=sys.stderr)
    started = time.monotonic()
    try:
        res = run_fuzz(n)
    finally:
        structlog.reset_defaults()
    took = time.monotonic() - started
    print(
        f"fuzz: {res.cases} cases in {took:.1f} s; Velodyne decodes {res.decoded}, "
        f"rejected with VelodyneDecodeError {res.rejected}; VESC frames recovered "
        f"{res.vesc_frames}; escaped {len(res.escaped)}"
    )
    for tb in res.escaped[:5]:
        print(tb)
    return 1 if res.escaped else 0


def run(args: argparse.Namespace) -> int:
    """Run every benchmark, print the table, write the JSON; exit 0 (1 if a part failed)."""
    if args.fuzz is not None:
        if args.fuzz < 1:
            print("racecar bench: --fuzz needs a positive number of cases", file=sys.stderr)
            return 2
        return run_fuzz_command(args.fuzz)
    import structlog

    from firmware_host.bench import decode, latency, process, report, vesc
    from firmware_host.logs import configure_logging

    plan = QUICK if args.quick else FULL
    pin: int | None = args.cpu
    if pin is not None and pin not in os.sched_getaffinity(0):
        print(
            f"racecar bench: --cpu {pin} is not a CPU this process may use "
            f"({sorted(os.sched_getaffinity(0))})",
            file=sys.stderr,
        )
        return 2
    workdir = args.workdir or Path(tempfile.mkdtemp(prefix="racecar-bench-"))
    workdir.mkdir(parents=True, exist_ok=True)
    log_file = (workdir / "bench.jsonl").open("w")
    # The in-process runtime logs here, not over the table.
    configure_logging(args.log_level or "info", "json", stream=log_file)
    doc = _Doc()
    failed = False
    started = time.monotonic()

    def say(text: str) -> None:
        print(text, flush=True)

    say(f"racecar bench{' --quick' if args.quick else ''}: work files in {workdir}")
    doc.put("machine", process.machine())

    say("vesc codec ...")
    for k, v in vesc.bench_vesc(plan.vesc_s).items():
        doc.put(k, v)

    say("decode ...")
    dec = decode.bench_decode(plan.decode_s, args.captures)
    reasons: dict[str, str] = dec.pop("reasons")
    for key in (
        "decode_pkts_per_s",
        "decode_pkts_per_s_per_packet",
        "velodyne_decoder_pkts_per_s",
        "decode_ratio_vs_velodyne_decoder",
        "velodyne_decoder_paths",
        "decode_batch_packets",
        "decode_3d_pkts_per_s",
        "decode_3d_ratio_vs_velodyne_decoder",
    ):
        doc.put(key, dec[key], reasons.get(key))
    doc.notes.append(
        f"decode: {dec['decode_packets']}; batched = {dec['decode_batch_packets']} packets "
        f"per feed (one rotation, the ScanDecoder's batch); median of {dec['decode_rounds']} "
        "interleaved passes"
    )

    def lat(spec: latency.LatencySpec) -> latency.LatencyResult:
        say(f"latency: {spec.name} (trigger={spec.trigger}, recording={spec.recording}) ...")
        res = latency.run_latency(spec, workdir, on_progress=say)
        doc.notes.extend(res.notes)
        if res.error:
            doc.notes.append(f"{spec.name}: {res.error}")
        return res

    main = lat(
        latency.LatencySpec(
            "sector",
            min_scans=plan.min_scans,
            min_duration=plan.latency_min_s,
            warmup=plan.warmup_s,
            max_duration=plan.latency_max_s,
        )
    )
    failed |= main.error is not None
    v, why = _hist_or_null(main.latency, main.error)
    doc.put("latency_scan_to_vesc_ms", v, why)
    v, why = _hist_or_null(main.hil, main.error)
    doc.put("latency_hil_ms", v, why)
    doc.put("loop_lateness_ms", main.lateness, main.error or "no ticks")
    n = main.latency.get("n") or 0
    if isinstance(n, int) and n < 1000:
        doc.notes.append(
            f"latency over {n} scans ({main.duration_s} s), fewer than the 1000 of the full run"
            + (" (--quick)" if args.quick else "")
        )
    doc.notes.append(f"latency runs: the sim car streamed {main.packets_per_s} packets/s")

    pin_keys = (
        "latency_scan_to_vesc_ms_pinned",
        "latency_hil_ms_pinned",
        "loop_lateness_ms_pinned",
    )
    doc.put("pinned_cpu", pin, "not measured: pass --cpu N")
    if pin is not None:
        pinned = lat(
            latency.LatencySpec(
                f"sector-pinned{pin}",
                cpu=pin,
                min_scans=plan.min_scans,
                min_duration=plan.latency_min_s,
                warmup=plan.warmup_s,
                max_duration=plan.latency_max_s,
            )
        )
        failed |= pinned.error is not None
        doc.put(pin_keys[0], *_hist_or_null(pinned.latency, pinned.error))
        doc.put(pin_keys[1], *_hist_or_null(pinned.hil, pinned.error))
        doc.put(pin_keys[2], pinned.lateness, pinned.error or "no ticks")
    else:
        for key in pin_keys:
            doc.put(key, None, "not measured: pass --cpu N")

    rot = lat(
        latency.LatencySpec(
            "rotation",
            trigger="rotation",
            min_scans=0,
            min_duration=plan.rotation_s,
            warmup=plan.warmup_s,
            max_duration=plan.rotation_s,
        )
    )
    failed |= rot.error is not None
    ages = {"sector": main.data_age, "full_rotation": rot.data_age}
    doc.put(
        "data_age_ms",
        ages,
        main.error or rot.error or "no scan-caused frames",
    )
    if any(a.get("n") == 0 for a in ages.values()):
        doc.reasons["data_age_ms"] = main.error or rot.error or "no scan-caused frames"

    try:
        import foxglove  # noqa: F401

        rec: latency.LatencyResult | None = lat(
            latency.LatencySpec(
                "recording",
                recording=True,
                min_scans=plan.recording_min_scans,
                min_duration=plan.latency_min_s,
                warmup=plan.warmup_s,
                max_duration=plan.latency_max_s,
            )
        )
    except ImportError as exc:
        rec = None
        why_rec = f"recording needs the viz extra ({exc})"
    if rec is not None:
        why_rec = rec.error or "no frames were timed"
        doc.put("latency_scan_to_vesc_ms_recording", *_hist_or_null(rec.latency, rec.error))
        doc.put("latency_hil_ms_recording", *_hist_or_null(rec.hil, rec.error))
        doc.put("loop_lateness_ms_recording", rec.lateness, why_rec)
    else:
        for key in (
            "latency_scan_to_vesc_ms_recording",
            "latency_hil_ms_recording",
            "loop_lateness_ms_recording",
        ):
            doc.put(key, None, why_rec)

    uv_keys = ("latency_scan_to_vesc_ms_uvloop", "latency_hil_ms_uvloop", "loop_lateness_ms_uvloop")
    if args.uvloop:
        try:
            import uvloop  # noqa: F401

            uv = lat(
                latency.LatencySpec(
                    "uvloop",
                    uvloop=True,
                    min_scans=plan.min_scans,
                    min_duration=plan.latency_min_s,
                    warmup=plan.warmup_s,
                    max_duration=plan.latency_max_s,
                )
            )
            doc.put(uv_keys[0], *_hist_or_null(uv.latency, uv.error))
            doc.put(uv_keys[1], *_hist_or_null(uv.hil, uv.error))
            doc.put(uv_keys[2], uv.lateness, uv.error or "no ticks")
        except ImportError as exc:
            for key in uv_keys:
                doc.put(key, None, f"uvloop is not installed ({exc})")
    else:
        for key in uv_keys:
            doc.put(key, None, "not measured: pass --uvloop")

    cpu: dict[str, Any] = {}
    cpu_pinned: dict[str, Any] = {"single": None, "dual": None}
    rates: dict[str, Any] = {}
    rss: list[float] = []
    cpu_why: list[str] = []
    try:
        import psutil  # noqa: F401

        for mode in ("single", "dual"):
            # Pinned right after unpinned: both see about the same machine.
            for cpu_pin in (None, pin) if pin is not None else (None,):
                where = "" if cpu_pin is None else f", runtime pinned to CPU {cpu_pin}"
                say(f"cpu: racecar run against racecar simcar, {mode} return{where} ...")
                r = process.run_cpu(mode, workdir, plan.cpu_warmup_s, plan.cpu_window_s, cpu_pin)
                if cpu_pin is None:
                    cpu[mode] = r.cpu_percent
                    rates[mode] = r.packets_per_s
                else:
                    cpu_pinned[mode] = r.cpu_percent
                if r.rss_peak_mb is not None:
                    rss.append(r.rss_peak_mb)
                if r.error:
                    failed = True
                    cpu_why.append(f"{mode}{where}: {r.error}")
        doc.notes.append(
            f"cpu: {plan.cpu_window_s:g} s windows after {plan.cpu_warmup_s:g} s of warm-up"
        )
    except ImportError as exc:
        cpu = {"single": None, "dual": None}
        rates = {"single": None, "dual": None}
        cpu_why.append(f"psutil is not installed ({exc}); pip install 'racecar-runtime[bench]'")
    doc.put("cpu_percent_one_core", cpu, "; ".join(cpu_why) or "not measured")
    doc.put(
        "cpu_percent_one_core_pinned",
        cpu_pinned if pin is not None else None,
        "; ".join(cpu_why) or "not measured: pass --cpu N",
    )
    doc.put("cpu_packets_per_s", rates, "; ".join(cpu_why) or "no health lines in the window")
    doc.put(
        "rss_mb",
        max(rss) if rss else None,
        "; ".join(cpu_why) or "the runtime process could not be measured",
    )

    out: dict[str, Any] = {k: doc.figures.get(k) for k in report.REQUIRED_KEYS}
    out.update({k: doc.figures.get(k) for k in report.EXTRA_KEYS})
    out["null_reasons"] = {
        k: v for k, v in doc.reasons.items() if report.nulls(doc.figures.get(k), k)
    }
    out["goals"] = report.goal_list(out)
    out["notes"] = doc.notes
    out["quick"] = bool(args.quick)
    out["command"] = "racecar " + shlex.join(sys.argv[1:]) if sys.argv[1:] else "racecar bench"
    out["elapsed_s"] = round(time.monotonic() - started, 1)
    say("")
    say(report.table(out))
    say(f"\n({out['elapsed_s']} s)")
    if args.json:
        report.write_json(out, Path(args.json))
        say(f"figures written to {args.json}")
    log_file.close()
    structlog.reset_defaults()  # nothing may log to the closed file
    return 1 if failed else 0
