"""``racecar soak``'s driving verdict from the ground truth: a car parked for good fails."""

from __future__ import annotations

from pathlib import Path

import pytest

from firmware_host.commands.soak import MOVING_GOAL, SoakResult, _truth_figures


def write_truth(out: Path, speeds: list[float], collided_at: int | None = None) -> None:
    lines = ["t,x,y,yaw,speed,steering,collided"]
    x = 0.0
    for i, v in enumerate(speeds):
        x += 0.1 * v
        lines.append(f"{0.1 * i:.1f},{x:.3f},0,0,{v},0,{int(i == collided_at)}")
    (out / "truth.csv").write_text("\n".join(lines) + "\n")


def result(moving: float | None, collisions: int | None = 0) -> SoakResult:
    return SoakResult(
        minutes=1.0,
        warmup_s=6.0,
        rows=[],
        rss_baseline_mb=60.0,
        rss_end_mb=61.0,
        rss_growth_mb=1.0,
        rss_goal_mb=5.0,
        worst_p99_ms=5.0,
        commands=600,
        packets=45000,
        drops={},
        udp_received=45000,
        exit_code=0,
        collisions=collisions,
        distance_m=10.0,
        moving_fraction=moving,
    )


def test_the_share_moving_counts_from_the_first_motion(tmp_path: Path) -> None:
    # Ten samples standing at the start (the runtime starting up), then ten moving and
    # ten parked: half of the time after it first moved.
    write_truth(tmp_path, [0.0] * 10 + [1.0] * 10 + [0.0] * 10)
    collisions, distance, moving = _truth_figures(tmp_path)
    assert collisions == 0
    assert distance == pytest.approx(1.0, abs=0.05)
    assert moving == pytest.approx(0.5)


def test_a_car_that_never_moves_drove_none_of_the_time(tmp_path: Path) -> None:
    write_truth(tmp_path, [0.0] * 20)
    assert _truth_figures(tmp_path)[2] == 0.0


def test_no_truth_is_no_figure(tmp_path: Path) -> None:
    assert _truth_figures(tmp_path) == (None, None, None)


def test_the_verdict_needs_the_car_to_drive_without_contact() -> None:
    assert result(1.0).passed
    assert not result(MOVING_GOAL - 0.01).passed
    assert not result(1.0, collisions=1).passed
    assert not result(None, collisions=None).passed
