"""`rover-vision store`: catalog, quarantine and models of a real store."""

from __future__ import annotations

import pyarrow as pa
from typer.testing import CliRunner

from cli.main import app
from schemas import QuarantineEntry, SchemaSpec, register
from storage import ModelRegistry, append_quarantine, open_store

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
