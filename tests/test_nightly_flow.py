"""The nightly flow under a real Prefect server, and the CLI that runs it."""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from roverpipeline.cli.main import app
from roverpipeline.schemas import ArtifactRef
from roverpipeline.storage import open_store, read_quarantine
from roverpipeline.synth.generate import SynthOptions


def _ref(data: dict) -> ArtifactRef:
    return ArtifactRef.from_dict(data)


@pytest.fixture(scope="module")
def small_drop(synth_drop) -> Path:
    return synth_drop(SynthOptions(sites=1, frames=2, seed=9, size=(128, 128)))


def test_nightly_flow_ingests_a_drop_and_reruns_cleanly(prefect_server, small_drop, tmp_path):
    from prefect.artifacts import Artifact

    from roverpipeline.flows.nightly import nightly

    store = tmp_path / "store"
    earlier = Artifact.get("nightly-outcomes")  # the session's server: other modules' runs
    first = nightly(drop=str(small_drop), store=str(store))
    assert first["counts"]["images_enhanced"] == 4 and first["enhanced"]["stage"] == "enhance"
    assert first["detections"]["stage"] == "detect"
    assert first["objects"]["stage"] == "triangulate" and first["matches"]["stage"] == "match"
    assert first["counts"]["objects"] == first["objects"]["rows"]
    assert first["counts"]["detections"] == first["detections"]["rows"]
    detections = open_store(str(store)).read_table(_ref(first["detections"]))
    assert set(detections.column("pair_id").to_pylist()) <= {
        r["pair_id"] for r in open_store(str(store)).read_table(_ref(first["pairs"])).to_pylist()
    }
    assert (
        first["counts"]["products_new"] == 4
        and first["counts"]["pairs"] == 2
        and not first["reused"]
    )
    files = sorted(p for p in store.rglob("*") if p.is_file())
    reports = [p for p in files if p.suffix == ".html"]
    assert [p.relative_to(store).parts[:2] for p in reports] == [("reports", "nightly")]
    assert first["report"] == str(reports[0])
    # the store holds Parquet, the run's report aside
    assert all(p.suffix == ".parquet" for p in files if p not in reports)
    second = nightly(drop=str(small_drop), store=str(store))
    assert second["products"] == first["products"]
    assert sorted(p for p in store.rglob("*") if p.is_file()) == files
    artifact = Artifact.get("nightly-outcomes")
    assert artifact is not None and "products_new" in str(artifact.data)
    assert earlier is None or artifact.id != earlier.id  # this test's runs published it


def test_a_run_resumed_after_ingest_says_what_it_wrote(prefect_server, small_drop, tmp_path):
    """A crash after ingest committed: the next run writes enhance to triangulate, and must
    not call itself a run that wrote nothing."""
    from roverpipeline.flows.nightly import nightly
    from roverpipeline.tasks import ingest

    store = tmp_path / "store"
    ingest.stage.execute(ingest.IngestConfig(), {"drop": str(small_drop)}, open_store(str(store)))
    resumed = nightly(drop=str(small_drop), store=str(store))
    assert not resumed["reused"] and resumed["counts"]["images_enhanced"] == 4
    assert nightly(drop=str(small_drop), store=str(store))["reused"]  # now nothing is written
    said = CliRunner().invoke(app, ["nightly", str(small_drop), "--store", str(store)])
    assert said.exit_code == 0 and "nothing written" in " ".join(said.output.split())


def test_cli_nightly_exit_codes_and_summary(prefect_server, small_drop, tmp_path):
    drop = tmp_path / "drop"
    shutil.copytree(small_drop / "nav", drop / "nav")
    broken = next((drop / "nav" / "data" / "calibrated").glob("*/*.png"))
    broken.write_bytes(b"")
    store = tmp_path / "store"
    result = CliRunner().invoke(
        app, ["nightly", str(drop), "--store", str(store)], terminal_width=120
    )
    assert result.exit_code == 0, result.output  # a quarantined product is not a failed run
    assert "products new" in result.output and "quarantined: empty_file" in result.output
    assert "images enhanced" in result.output
    report = " ".join(result.output.split()).split("report: ", 1)[1].split(".html")[0] + ".html"
    assert Path(report).is_file() and Path(report).parent == store / "reports" / "nightly"
    assert (store / "quarantine").is_dir()
    assert read_quarantine(open_store(str(store))).num_rows >= 1
    missing = CliRunner().invoke(app, ["nightly", str(tmp_path / "nowhere"), "--store", str(store)])
    assert missing.exit_code == 2 and "nowhere: no such folder" in missing.output


@pytest.mark.slow
@pytest.mark.long
def test_demo_renders_a_drop_and_shows_its_detections(prefect_server, tmp_path, monkeypatch):
    import roverpipeline.synth.generate

    asked, generate = [], roverpipeline.synth.generate.generate

    def smaller(root, options):
        """The demo's drop at 256 x 256: at its full size, rendering and running it take
        about a minute here, and nothing below looks at the size."""
        asked.append(options)
        return generate(root, dataclasses.replace(options, size=(256, 256)))

    monkeypatch.setattr(roverpipeline.synth.generate, "generate", smaller)
    result = CliRunner().invoke(app, ["demo", "--out", str(tmp_path / "demo")], terminal_width=140)
    assert result.exit_code == 0, result.output
    assert "pairs" in result.output and "detections:" in result.output
    assert "objects:" in result.output and "objects dropped before triangulation" in result.output
    assert (tmp_path / "demo" / "drop" / "preview.png").is_file()
    again = CliRunner().invoke(app, ["demo", "--out", str(tmp_path / "demo")], terminal_width=140)
    assert again.exit_code == 0 and "drop already ingested" in again.output
    # what the README says the demo renders, once
    assert asked == [SynthOptions(sites=1, frames=3, seed=0, preview=True, supersample=True)]


def test_a_drop_copied_again_commits_no_empty_artifacts(prefect_server, small_drop, tmp_path):
    """The same products copied again (new file times, so a new listing): ingest accounts
    for every file as known and pairs nothing new, and no stage after it runs."""
    from roverpipeline.flows.nightly import nightly

    store = tmp_path / "store"
    first = nightly(drop=str(small_drop), store=str(store))
    again_drop = tmp_path / "copied"
    shutil.copytree(small_drop / "nav", again_drop / "nav", copy_function=shutil.copyfile)
    again = nightly(drop=str(again_drop), store=str(store))
    assert again["products"]["key"] != first["products"]["key"]  # another listing
    assert again["counts"]["pairs"] == 0 and again["counts"]["products_known"] == 4
    assert again["counts"]["files_known"] == first["counts"]["files_ingested"]
    assert not {"enhanced", "detections", "matches", "objects"} & set(again)
    opened = open_store(str(store))
    for stage in ("enhance", "detect", "match", "match_rejections", "triangulate"):
        assert len(opened.catalog(stage)) == 1, stage  # the first run's only
    said = CliRunner().invoke(app, ["nightly", str(again_drop), "--store", str(store)])
    assert said.exit_code == 0 and "products known" in said.output


def test_a_report_that_fails_never_fails_the_committed_run(prefect_server, small_drop, tmp_path):
    """A `truth/` beside the drop that is not the drop's (here: its objects table broken) made
    the report raise after every stage had committed, and the run exited 1."""
    drop = tmp_path / "drop"
    shutil.copytree(small_drop, drop)
    (drop / "truth" / "objects.parquet").write_bytes(b"not a parquet file")
    store = tmp_path / "store"
    result = CliRunner().invoke(app, ["nightly", str(drop), "--store", str(store)])
    assert result.exit_code == 0, result.output
    assert "warning: the report was not written" in result.output
    assert "objects.parquet" in result.output and "committed" in result.output
    from roverpipeline.flows.nightly import nightly

    again = nightly(drop=str(drop), store=str(store))  # every stage found, nothing lost
    assert (
        again["reused"] and "report_error" in again and again["objects"]["stage"] == "triangulate"
    )
