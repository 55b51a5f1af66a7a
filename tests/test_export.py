"""The export stage: what a reconstruct flow run writes into `out` is what `rover-vision
reconstruct --out` writes, byte for byte; a second export rewrites nothing and a deleted or
edited file comes back; an s3:// prefix gets the same bytes."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest
from typer.testing import CliRunner

from roverpipeline.cli.main import app
from roverpipeline.schemas import ArtifactRef
from roverpipeline.storage import open_store
from roverpipeline.synth.generate import SynthOptions
from roverpipeline.tasks import export

SITE = SynthOptions(sites=1, frames=2, seed=9, size=(256, 256))
NAMES = {"cloud.ply", "mesh.ply", "cloud-top.png", "cloud-rover.png", "dem.png", "dem-sigma.png"}
NAMES |= {"hillshade.png", "ortho.png", "hazards.png", "checks.json"}


def _files(out: Path) -> dict[str, bytes]:
    """Every file under `out` by its path there."""
    return {p.relative_to(out).as_posix(): p.read_bytes() for p in out.rglob("*") if p.is_file()}


@pytest.fixture(scope="module")
def flow_run(prefect_api, synth_drop, tmp_path_factory):
    """A small drop reconstructed (truth poses) by the flow, exporting into a folder; returns
    the flow's parameters and result."""
    from roverpipeline.flows.reconstruct import reconstruct

    root = synth_drop(SITE)
    where = tmp_path_factory.mktemp("export")
    parameters = {
        "drop": str(root),
        "store": str(where / "store"),
        "out": str(where / "flow-out"),
        "poses": "truth",
        "truth": str(root / "truth"),
    }
    with prefect_api.active():
        result = reconstruct(**parameters)
    return parameters, result


@pytest.mark.slow
def test_the_flow_exports_the_bytes_the_command_writes(prefect_server, flow_run, tmp_path):
    parameters, result = flow_run
    out, cli_out = Path(parameters["out"]), tmp_path / "cli-out"
    truth = ["--poses", "truth", "--truth", parameters["truth"]]
    command = ["reconstruct", parameters["drop"], "--store", parameters["store"]]
    made = CliRunner().invoke(app, [*command, "--out", str(cli_out), *truth])
    assert made.exit_code == 0, made.output
    [site] = [p.name for p in out.iterdir()]
    flow_files, cli_files = _files(out), _files(cli_out)
    names = {path.removeprefix(f"{site}/") for path in flow_files}
    assert names == NAMES | {f"{site}-terrain.tif", f"{site}-classes.tif"}, names
    assert flow_files.keys() == cli_files.keys()
    for path, data in flow_files.items():  # the PLY and GeoTIFF files above all: rendered twice
        assert data == cli_files[path], path
    store = open_store(parameters["store"])
    for row in store.read_table(ArtifactRef.from_dict(result["site_models"])).to_pylist():
        assert flow_files[f"{site}/{row['kind']}.ply"] == row["ply"]  # the fuse stage's bytes
    rows = store.read_table(ArtifactRef.from_dict(result["exports"])).to_pylist()
    assert [r["path"] for r in rows] == [str(out / site / r["name"]) for r in rows]
    for row in rows:
        data = flow_files[f"{site}/{row['name']}"]
        assert (row["bytes"], row["sha256"]) == (len(data), hashlib.sha256(data).hexdigest())
    printed = made.output.replace("\n", "")
    assert str(cli_out / site) in printed and "cloud.ply" in printed
    assert f"files: {len(cli_files)} written, 0 already there" in printed


@pytest.mark.slow
def test_a_second_export_rewrites_nothing_and_restores_what_was_changed(prefect_server, flow_run):
    from roverpipeline.flows.reconstruct import reconstruct

    parameters, first = flow_run
    out = Path(parameters["out"])
    files = sorted(p for p in out.rglob("*") if p.is_file())
    stamps = {p: p.stat().st_mtime_ns for p in files}
    again = reconstruct(**parameters)
    assert again["counts"]["files_written"] == 0
    assert again["counts"]["files_unchanged"] == len(files)
    assert again["exports"] == first["exports"] and again["reused"]
    assert {p: p.stat().st_mtime_ns for p in files} == stamps
    deleted, edited = files[0], files[1]
    kept = {p: p.read_bytes() for p in (deleted, edited)}
    deleted.unlink()
    edited.write_bytes(b"edited")
    third = reconstruct(**parameters)  # the export's task is never served from Prefect's cache
    assert third["counts"]["files_written"] == 2 and not third["reused"]
    assert {p: p.read_bytes() for p in kept} == kept
    assert all(p.stat().st_mtime_ns == stamps[p] for p in files if p not in kept)


@pytest.mark.slow
def test_an_export_to_an_s3_prefix_writes_the_same_bytes(flow_run, s3_server, monkeypatch):
    monkeypatch.setenv("AWS_ENDPOINT_URL", s3_server.url)
    monkeypatch.setenv("AWS_ACCESS_KEY_ID", "testing")
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "testing")
    monkeypatch.setenv("AWS_DEFAULT_REGION", "us-east-1")
    parameters, result = flow_run
    prefix = s3_server.uri()
    inputs = {name: ArtifactRef.from_dict(result[name]) for name in export.ARTIFACTS}
    inputs["out"] = prefix
    store = open_store(parameters["store"])
    done = export.stage.execute(export.ExportConfig(), inputs, store)
    local = _files(Path(parameters["out"]))
    assert done.counts == {"files_written": len(local), "files_unchanged": 0}
    client = s3_server.client()
    folder = prefix.removeprefix(f"s3://{s3_server.bucket}/")
    listed = client.list_objects_v2(Bucket=s3_server.bucket, Prefix=f"{folder}/")["Contents"]
    remote = {
        item["Key"].removeprefix(f"{folder}/"): client.get_object(
            Bucket=s3_server.bucket, Key=item["Key"]
        )["Body"].read()
        for item in listed
    }
    assert remote == local
    rows = store.read_table(done.outputs["exports"]).to_pylist()
    assert all(r["path"] == f"{prefix}/{r['site_id']}/{r['name']}" for r in rows)
    again = export.stage.execute(export.ExportConfig(), inputs, store)
    assert again.counts == {"files_written": 0, "files_unchanged": len(local)} and again.reused
