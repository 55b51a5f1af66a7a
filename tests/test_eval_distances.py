"""`rover-vision eval-distances` on a synthetic drop the shipped networks never saw."""

from __future__ import annotations

import json

import pytest
from prefect.testing.utilities import prefect_test_harness
from typer.testing import CliRunner

from roverpipeline.cli.main import app
from roverpipeline.synth.generate import SynthOptions, generate

KEYS = {
    "paper_vs_cahv_median_cm",
    "paper_vs_cahv_iqr_cm",
    "physics_vs_cahv_median_cm",
    "cahv_vs_truth_median_cm",
    "paper_vs_truth_median_cm",
    "objects_vs_truth_median_pct",
    "n_points",
    "n_objects",
}


@pytest.mark.slow
@pytest.mark.long
def test_figures_and_plots_of_a_held_out_drop(tmp_path, monkeypatch):
    generate(tmp_path / "drop", SynthOptions(sites=1, frames=3, seed=3100))
    monkeypatch.setenv("PREFECT_HOME", str(tmp_path / "prefect"))
    out = tmp_path / "eval" / "distances.json"
    args = [
        "eval-distances",
        "--drop",
        str(tmp_path / "drop"),
        "--truth",
        str(tmp_path / "drop" / "truth"),
    ]
    args += ["--store", str(tmp_path / "store"), "--json", str(out), "--pairs", "all"]
    with prefect_test_harness(server_startup_timeout=90):
        result = CliRunner().invoke(app, args, terminal_width=140)
    assert result.exit_code == 0, result.output
    figures = json.loads(out.read_text())
    assert KEYS <= set(figures) and figures["held_out_pairs"] == 3
    assert figures["n_points"] > 200 and len(figures["paper_vs_cahv_iqr_cm"]) == 2
    assert (
        figures["paper_vs_cahv_median_cm"] <= 2.26 and figures["physics_vs_cahv_median_cm"] <= 0.5
    )
    assert figures["cahv_vs_truth_median_pct"] <= 1.0
    _check_bands(figures, result.output)
    for plot in ("true_vs_predicted.png", "error_by_distance.png"):
        assert (out.parent / plot).stat().st_size > 10_000
    bad = CliRunner().invoke(app, [*args[:-1], "some"])
    assert bad.exit_code == 2 and "test or all" in bad.output


def _check_bands(figures: dict, output: str) -> None:
    """The figures per band of true range: every band listed with its counts, its medians
    null only where it holds nothing, the stereo limit growing as Z^2; printed as a table."""
    bands = figures["bands"]
    assert [b["band_m"] for b in bands] == [[1, 2], [2, 5], [5, 10], [10, 20]]
    assert figures["sigma_d_px"] == 0.25 and bands[0]["n_points"] > 100
    for band in bands:
        assert (band["paper_vs_cahv_median_cm"] is None) == (band["n_points"] == 0)
        assert (band["objects_vs_truth_median_pct"] is None) == (band["n_objects"] == 0)
        lo, hi = band["band_m"]
        near, far = band["stereo_limit_cm_at_edges"]
        assert far / near == pytest.approx((hi / lo) ** 2)
    # The Pragyan rig: f about 1400 px, B 0.242 m, so 0.25 px at 1 m is about 0.074 cm.
    assert bands[0]["stereo_limit_cm_at_edges"][0] == pytest.approx(0.0737, abs=0.001)
    assert "by true range" in output and "stereo limit cm, edges" in output


def test_scoring_networks_needs_no_torch():
    """The networks are ONNX, run by onnxruntime: evaluating them works on the core install."""
    import subprocess
    import sys

    code = (
        "import sys; sys.modules['torch'] = None\n"
        "import roverpipeline.training.eval_distances, roverpipeline.training.distance_plots\n"
        "import roverpipeline.training.ann_data\n"
        "print('ok')\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    assert done.stdout.strip() == "ok", done.stderr[-1500:]
