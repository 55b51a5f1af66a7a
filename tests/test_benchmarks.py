"""Every benchmark script starts as its docstring says (`python benchmarks/NAME.py`): its
imports resolve from the repository, not from a sibling script of the same name."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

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
def test_nightly_benchmark_times_every_stage_on_a_small_drop():
    """benchmarks/nightly.py end to end on two small pairs: the flow under Prefect's
    temporary server, every stage in its table, the onboard chain beside it."""
    script = Path(__file__).resolve().parents[1] / "benchmarks" / "nightly.py"
    done = subprocess.run(
        [sys.executable, str(script), "--sites", "1", "--frames", "2", "--size", "128"],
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
