"""``racecar lidar info`` and ``racecar lidar export`` on a real capture."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from firmware_host.cli import main
from tests.conftest import find_data


def test_info(capsys: pytest.CaptureFixture[str]) -> None:
    path = find_data("velodyne/vlp-16-test-90deg-1-50-frames.pcap")
    assert main(["lidar", "info", str(path), "--model", "VLP-16"]) == 0
    out = capsys.readouterr().out
    assert "VLP-16 (configured)" in out
    assert "0x21 HDL-32E x1902" in out and "1902 packets disagree" in out
    assert "0x37 strongest" in out
    assert "data packets   1902" in out and "position pkts  367" in out
    assert "rotations      50 complete" in out
    rpm = float(out.split("rpm")[1].split()[0])
    assert rpm == pytest.approx(1200, rel=0.02)
    assert out.count("\n") >= 16 + 10  # one line per ring


def test_export(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = find_data("velodyne/sample_velodyne_vlp16_gps.pcap")
    out = tmp_path / "scans.npz"
    assert main(["lidar", "export", str(path), "--out", str(out), "--mode", "ring"]) == 0
    d = np.load(out)
    assert d["scan_ranges"].shape == (3, 1440)
    offsets = d["rotation_offsets"]
    assert offsets.shape == (4,) and offsets[-1] == d["points_x"].size
    assert np.all(np.isfinite(d["points_x"]))
    assert set(np.unique(d["points_ring"]).tolist()) == set(range(16))
    assert "3 rotations" in capsys.readouterr().out


def test_missing_file_fails_cleanly(tmp_path: Path) -> None:
    assert main(["lidar", "info", str(tmp_path / "nope.pcap")]) == 1
