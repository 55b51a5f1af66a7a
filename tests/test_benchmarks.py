"""Every benchmark script starts as its docstring says (`python benchmarks/NAME.py`): its
imports resolve from the repository, not from a sibling script of the same name. Some scripts
also run end to end on a small input, and the real-pairs script's ground plane is checked."""

from __future__ import annotations

import importlib.util
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

BENCHMARKS = sorted((Path(__file__).resolve().parents[1] / "benchmarks").glob("*.py"))


@pytest.mark.parametrize("script", BENCHMARKS, ids=lambda p: p.name)
def test_benchmark_script_starts(script):
    done = subprocess.run(
        [sys.executable, str(script), "--help"], capture_output=True, text=True, check=False
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert "usage:" in done.stdout


@pytest.mark.slow
@pytest.mark.long
@pytest.mark.parametrize(
    ("flags", "drop"),
    [([], "with its truth beside it"), (["--without-truth"], "without truth")],
    ids=["synthetic-drop", "archive-drop"],
)
def test_nightly_benchmark_times_every_stage_on_a_small_drop(flags, drop):
    """benchmarks/nightly.py end to end on two small pairs: the flow under Prefect's
    temporary server, every stage in its table, the onboard chain beside it; on the rendered
    drop with its truth, or on its nav/ alone as an archive delivers it."""
    script = Path(__file__).resolve().parents[1] / "benchmarks" / "nightly.py"
    done = subprocess.run(
        [sys.executable, str(script), "--sites", "1", "--frames", "2", "--size", "128", *flags],
        capture_output=True,
        text=True,
        check=False,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    table = [line for line in done.stdout.splitlines() if line.startswith("| ")]
    assert table[0].split("|")[1].strip() == "stage"
    rows = [line.split("|")[1].strip() for line in table[1:]]
    stages = ["ingest", "enhance", "detect", "match", "triangulate"]
    assert rows[:5] == stages and rows[-1] == "flow"
    assert rows[5:-1] in ([], ["report"])  # the flow's run report, where it writes one
    assert "pairs/min, " in done.stdout and "for 2 pairs" in done.stdout
    assert done.stdout.count("overhead (flow - onboard) / onboard = ") == 2
    assert f"the drop {drop}" in " ".join(done.stdout.split())


@pytest.mark.slow
@pytest.mark.long
def test_reconstruct_benchmark_times_every_stage_and_scores_the_site():
    """benchmarks/reconstruct.py on three small rendered pairs: a row for every stage of the
    reconstruct flow, the goal's ratio, and the site against its truth (camera centres
    0.34 mm off on this drop)."""
    script = Path(__file__).resolve().parents[1] / "benchmarks" / "reconstruct.py"
    done = subprocess.run(
        [sys.executable, str(script), "--frames", "3", "--size", "384"],
        capture_output=True,
        text=True,
        check=False,
        timeout=600,
        env={**os.environ, "COLUMNS": "200"},
    )
    assert done.returncode == 0, done.stderr[-2000:]
    rows = {line.split("│")[1].strip(): line for line in done.stdout.splitlines() if "│" in line}
    stages = ["ingest", "enhance", "detect", "match", "triangulate", "depth", "place", "fuse"]
    assert set(stages + ["terrain", "cross_check", "total"]) <= set(rows), sorted(rows)
    ratio = re.search(r"cross-check\) / depth = ([0-9.]+) \(at most 1\)", done.stdout)
    assert ratio and float(ratio.group(1)) > 0
    centre = float(rows["pose_center_error_mm"].split("│")[2])
    assert centre < 1.0, centre


def _script_module(name: str):
    """A benchmark script imported as a module, for its functions."""
    path = Path(__file__).resolve().parents[1] / "benchmarks" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(f"benchmark_{name}", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def test_real_pairs_ground_plane_keeps_the_rocks_out():
    """The camera's height above a tilted ground strewn with rocks and noisy far points is the
    ground's, not a plane pulled up by the rest."""
    rng = np.random.default_rng(3)
    xy = rng.uniform([2.0, -6.0], [15.0, 6.0], (20_000, 2))
    z = 0.05 * xy[:, 0] + rng.normal(0.0, 0.01, len(xy))  # z down: the ground 5 % downhill
    ground = np.column_stack([xy, z])
    rocks = ground[:6_000] - np.column_stack([np.zeros((6_000, 2)), rng.uniform(0.1, 0.5, 6_000)])
    points = np.concatenate([ground, rocks, rng.uniform(-2.0, 15.0, (2_000, 3))])
    camera = np.array([0.0, 0.0, -1.9])
    height, share = _script_module("real_pairs").ground_plane_height(points, camera)
    assert height == pytest.approx(1.9 / np.sqrt(1 + 0.05**2), abs=0.005)
    assert share == pytest.approx(20_000 / len(points), abs=0.03)


@pytest.mark.slow
@pytest.mark.long
def test_real_pairs_benchmark_on_one_real_pair(tmp_path):
    """benchmarks/real_pairs.py on the sol-1280 pair: paired alone and in the flat drop of every
    pair, every stage costed, and the JSON rows beside the table."""
    module = _script_module("real_pairs")
    if not (module.REALDATA / "m2020_raw_api_pair").is_dir():
        pytest.skip("the real Mars 2020 pairs are in the project's shared folder, absent here")
    rows_path = tmp_path / "rows.json"
    done = subprocess.run(
        [sys.executable, module.__file__, "--pair", "sol1280/01", "--json", str(rows_path)],
        capture_output=True,
        text=True,
        check=False,
        timeout=900,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert "| sol1280/01 " in done.stdout and "| summary " in done.stdout
    row, total = json.loads(rows_path.read_text())
    assert row["paired_alone"] and row["paired_flat"] and total["paired_flat"] == "1/1"
    assert set(row["stages"]) == {*module.STAGES, "depth --mono mono"}
    assert row["camera_height_model_m"] == pytest.approx(1.9, abs=0.02)
    assert 0.0 < row["stereo_valid"] <= 1.0 and row["dense_sparse_n"] > 0
    assert sum(row[f"dem_{v}"] for v in ("safe", "hazard", "unknown")) == pytest.approx(1.0)


@pytest.mark.long
def test_depth_memory_benchmark_measures_each_drop(tmp_path):
    """benchmarks/depth_memory.py end to end on two small drops: a row for each, its memory
    sampled over both halves of the stage's run."""
    script = Path(__file__).resolve().parents[1] / "benchmarks" / "depth_memory.py"
    args = ["--frames", "1", "2", "--size", "256", "--no-mono", "--work", str(tmp_path)]
    done = subprocess.run(
        [sys.executable, str(script), *args],
        capture_output=True,
        text=True,
        check=False,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    rows = [line.split("│")[1:-1] for line in done.stdout.splitlines() if line.count("│") == 7]
    assert [row[0].strip() for row in rows] == ["1", "2"]
    for row in rows:
        halves = [float(cell.strip().lstrip("+")) for cell in row[2:5]]
        first, second, peak = halves  # a half can add nothing: a 256 px pair is a few MB
        assert peak > 0 and min(first, second) >= 0 and peak >= max(first, second) - 1
    assert not list(tmp_path.glob("*-depth"))  # each run's copy of the store is gone
