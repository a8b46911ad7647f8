"""Ground-truth CSV files: exact columns, obstacle rows, flushing on every exit path."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from drivers.sim.obstacles import Obstacle
from drivers.sim.truth import OBSTACLE_COLUMNS, TRUTH_COLUMNS, TruthWriter
from drivers.sim.vehicle import Vehicle
from drivers.sim.world import World

WORLD = World(
    "t",
    segments=np.array([[3.0, -5.0, 3.0, 5.0]]),
    obstacles=(
        Obstacle(0.04, 0.25, x=2.0, y=1.0, name="bottle"),
        Obstacle(0.25, 1.7, path=[(0.0, -2.0, -2.0), (1.0, -2.0, 2.0)]),
    ),
)


def read(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def test_truth_and_obstacle_rows(tmp_path: Path) -> None:
    car = Vehicle(WORLD)
    car.command(1.0, 0.0)
    with TruthWriter(tmp_path, WORLD.obstacles) as truth:
        for _ in range(100):
            truth.record(car.step(0.01))
    header = (tmp_path / "truth.csv").read_text().splitlines()[0]
    assert header == "t,x,y,yaw,speed,steering,collided"
    rows = read(tmp_path / "truth.csv")
    assert len(rows) == 100
    assert tuple(rows[0]) == TRUTH_COLUMNS
    assert float(rows[-1]["t"]) == pytest.approx(1.0)
    assert float(rows[-1]["x"]) == pytest.approx(car.state.x, abs=1e-5)
    assert {r["collided"] for r in rows} == {"0"}
    obs = read(tmp_path / "obstacles.csv")
    assert tuple(obs[0]) == OBSTACLE_COLUMNS
    assert len(obs) == 200
    assert [r["id"] for r in obs[:2]] == ["bottle", "1"]
    walker = [r for r in obs if r["id"] == "1"]
    assert float(walker[49]["y"]) == pytest.approx(0.0, abs=1e-9)  # t = 0.5
    assert float(walker[0]["radius"]) == 0.25


def test_collision_rows_and_thinning(tmp_path: Path) -> None:
    car = Vehicle(WORLD)  # drives into the wall at x = 3 (front at 2.56 m when x = 2.1)
    car.command(2.0, 0.0)
    with TruthWriter(tmp_path, min_interval=0.1) as truth:
        for _ in range(1500):
            truth.record(car.step(0.002))
    rows = read(tmp_path / "truth.csv")
    collided = [r["collided"] for r in rows]
    assert collided[-1] == "1"
    assert collided.count("1") >= 1 and collided[0] == "0"
    ts = np.array([float(r["t"]) for r in rows])
    assert 25 <= len(rows) <= 35  # 3 s at 10 Hz, plus the collision edge
    assert np.all(np.diff(ts) > 0)
    assert not (tmp_path / "obstacles.csv").exists()  # no obstacles given


def test_rows_are_on_disk_after_an_exception(tmp_path: Path) -> None:
    car = Vehicle(WORLD)
    with pytest.raises(RuntimeError), TruthWriter(tmp_path, WORLD.obstacles) as truth:
        for _ in range(10):
            truth.record(car.step(0.01))
        raise RuntimeError("scenario crashed")
    assert truth.closed
    assert len(read(tmp_path / "truth.csv")) == 10
    assert len(read(tmp_path / "obstacles.csv")) == 20
    truth.close()  # idempotent
    with pytest.raises(ValueError):
        truth.record(car.state)


def test_periodic_flush_makes_rows_visible_while_open(tmp_path: Path) -> None:
    car = Vehicle(WORLD)
    truth = TruthWriter(tmp_path, flush_interval=0.5)
    try:
        for _ in range(60):
            truth.record(car.step(0.01))
        assert len(read(tmp_path / "truth.csv")) >= 50
    finally:
        truth.close()
