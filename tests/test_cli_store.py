"""`rover-vision store`: catalog, quarantine, models and verify of a real store."""

from __future__ import annotations

import pyarrow as pa
import pyarrow.parquet as pq
from typer.testing import CliRunner

from roverpipeline.cli.main import app
from roverpipeline.schemas import MANIFEST, QuarantineEntry, SchemaSpec, register
from roverpipeline.schemas.spec import VERSION_KEY
from roverpipeline.storage import ModelRegistry, append_quarantine, layout, open_store

runner = CliRunner()
CLI_TEST = register(SchemaSpec("cli_test_rows", 1, pa.schema([("value", pa.int64())])))


def test_catalog_lists_committed_artifacts(tmp_path):
    store = open_store(str(tmp_path / "store"))
    with store.writer("demo", CLI_TEST, stage_version=1, params={"n": 3}) as out:
        out.write(pa.table({"value": [1, 2, 3]}))
    result = runner.invoke(app, ["store", "catalog", str(tmp_path / "store")], terminal_width=200)
    assert result.exit_code == 0, result.output
    assert "1 committed artifacts" in result.output
    assert out.ref.key in result.output and "demo" in result.output


def test_quarantine_lists_rows_and_counts_by_code(tmp_path):
    store = open_store(str(tmp_path / "store"))
    append_quarantine(
        store,
        [
            QuarantineEntry("nav/a.png", "ingest", "truncated_png", "a.png: PNG ends early"),
            QuarantineEntry("nav/b.xml", "ingest", "bad_label", "b.xml: not XML"),
            QuarantineEntry("nav/c.png", "ingest", "truncated_png", "c.png: PNG ends early"),
        ],
    )
    result = runner.invoke(
        app, ["store", "quarantine", str(tmp_path / "store")], terminal_width=200
    )
    assert result.exit_code == 0, result.output
    assert "3 quarantined items" in result.output
    assert "truncated_png: 2" in result.output and "bad_label: 1" in result.output


def test_models_lists_registered_models(tmp_path):
    store = open_store(str(tmp_path / "store"))
    sha = ModelRegistry(store).register(
        b"not really onnx", name="ann", rig_id="f" * 64, card="# card", metrics={"mae_cm": 2.5}
    )
    result = runner.invoke(app, ["store", "models", str(tmp_path / "store")], terminal_width=200)
    assert result.exit_code == 0, result.output
    assert sha[:16] in result.output and "mae_cm=2.5" in result.output


def test_bad_store_uri_is_a_clear_error():
    result = runner.invoke(app, ["store", "catalog", "ftp://somewhere/store"])
    assert result.exit_code == 2
    assert "unsupported scheme" in result.output


def test_a_store_that_is_not_there_is_a_clear_error(tmp_path):
    result = runner.invoke(app, ["store", "catalog", str(tmp_path / "typo")], terminal_width=200)
    assert result.exit_code == 2
    assert "typo: no store there" in " ".join(result.output.split())  # rich wraps lines


def test_a_bad_stage_name_is_a_clear_error(tmp_path):
    (tmp_path / "store").mkdir()
    result = runner.invoke(
        app, ["store", "catalog", str(tmp_path / "store"), "--stage", "a/b"], terminal_width=200
    )
    assert result.exit_code == 2, result.output
    assert "one path segment" in " ".join(result.output.split())


def _verify(*args: str):
    return runner.invoke(app, ["store", "verify", *args], terminal_width=200)


def test_verify_reports_each_broken_file_on_a_line_and_repair_clears_it(tmp_path):
    store = open_store(str(tmp_path / "store"))
    refs = []
    for n in (1, 2):
        with store.writer("demo", CLI_TEST, stage_version=1, params={"n": n}) as out:
            out.write(pa.table({"value": list(range(n))}))
        refs.append(out.ref)
    clean = _verify(store.uri)
    assert clean.exit_code == 0, clean.output
    assert clean.output.strip() == "2 artifacts checked, 0 broken"
    (entry,) = store.manifest(refs[1]).files
    (tmp_path / "store" / entry.path).unlink()
    found = _verify(store.uri)
    assert found.exit_code == 1, found.output
    assert found.output.splitlines() == [
        f"demo/{refs[1].key}  {entry.path}  missing",
        "2 artifacts checked, 1 broken",
        "--repair removes the broken artifacts' manifests",
    ]
    repaired = _verify(store.uri, "--repair")
    assert repaired.exit_code == 0, repaired.output
    assert repaired.output.splitlines()[-1] == (
        f"removed the manifest of demo/{refs[1].key}: the next run makes it again"
    )
    assert not store.exists(refs[1]) and store.exists(refs[0])
    after = _verify(store.uri)
    assert after.exit_code == 0 and "1 artifacts checked, 0 broken" in after.output


def test_verify_exits_1_when_repair_leaves_a_problem(tmp_path):
    """A manifest newer code wrote is not this code's to judge: reported, kept."""
    store = open_store(str(tmp_path / "store"))
    with store.writer("demo", CLI_TEST, stage_version=1, params={"n": 1}) as out:
        out.write(pa.table({"value": [1]}))
    full = tmp_path / "store" / layout.manifest_path("demo", out.ref.key)
    table = pq.read_table(full)
    newer = {**table.schema.metadata, VERSION_KEY: str(MANIFEST.version + 1).encode()}
    pq.write_table(table.replace_schema_metadata(newer), full)
    result = _verify(store.uri, "--repair")
    assert result.exit_code == 1, result.output
    assert "written by newer code" in result.output and "removed" not in result.output
    assert full.exists()


def test_verify_of_a_store_that_is_not_there_is_a_clear_error(tmp_path):
    result = _verify(str(tmp_path / "typo"))
    assert result.exit_code == 2 and "typo: no store there" in " ".join(result.output.split())
