"""The rover-vision command line, run as a user runs it."""

from __future__ import annotations

import functools
import importlib.util
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from camera_fixtures import ISRO
from cli_probe import MODULES_AT_EXIT
from typer.testing import CliRunner

import rovervision
from roverpipeline.cli.main import app

runner = CliRunner()


def test_help_lists_the_subcommands():
    result = runner.invoke(app, ["--help"])
    assert result.exit_code == 0
    for command in ("camera", "version"):
        assert command in result.output


def test_console_script_runs():
    script = Path(sys.executable).parent / "rover-vision"
    result = subprocess.run([str(script), "version"], capture_output=True, text=True, check=False)
    assert result.returncode == 0
    assert result.stdout.strip() == rovervision.__version__
    # the version is the newest release the changelog names
    changelog = (Path(__file__).resolve().parents[1] / "CHANGELOG.md").read_text()
    assert (
        re.search(r"^## \[(\d+\.\d+\.\d+)\]", changelog, re.MULTILINE)[1] == rovervision.__version__
    )


def test_camera_show_prints_the_internal_quantities():
    result = runner.invoke(
        app, ["camera", "show", str(ISRO / "ch3_nav_left_cahv.txt"), "--units", "mm"]
    )
    assert result.exit_code == 0, result.output
    assert "1399.8237" in result.output and "491.5104" in result.output
    assert "1024 x 1024" in result.output


def test_camera_rig_prints_the_baseline_and_rig_id():
    result = runner.invoke(
        app,
        [
            "camera",
            "rig",
            str(ISRO / "ch3_nav_left_cahv.txt"),
            str(ISRO / "ch3_nav_right_cahv.txt"),
            "--units",
            "mm",
        ],
    )
    assert result.exit_code == 0, result.output
    assert "0.242059 m" in result.output


@pytest.mark.parametrize("depth", [0, 6])
def test_bad_model_file_is_a_clear_error(tmp_path, depth: int):
    """One line naming the file, however long its path (the console is 80 columns here)."""
    folder = tmp_path.joinpath(*["a-long-folder-name"] * depth)
    folder.mkdir(parents=True, exist_ok=True)
    bad = folder / "left.cahv"
    bad.write_text("C = 1 2\n")
    result = runner.invoke(app, ["camera", "show", str(bad), "--units", "m"])
    assert result.exit_code == 2
    (line,) = result.output.splitlines()
    assert str(bad) in line and "C needs 3 numbers" in line


def test_units_are_required():
    result = runner.invoke(app, ["camera", "show", str(ISRO / "ch3_nav_left_cahv.txt")])
    assert result.exit_code != 0
    assert "--units" in result.output


def test_train_detector_needs_a_data_file(tmp_path):
    result = runner.invoke(
        app, ["train-detector", "--data", str(tmp_path / "none.yaml"), "--out", str(tmp_path)]
    )
    assert result.exit_code == 2 and "no such data.yaml" in result.output


def test_train_detector_checks_its_evaluation_folders_before_training(tmp_path, monkeypatch):
    import roverpipeline.flows.train_detector

    def flow(**kwargs):
        raise AssertionError("trained although an evaluation folder is missing")

    monkeypatch.setattr(roverpipeline.flows.train_detector, "train_detector", flow)
    (tmp_path / "data.yaml").write_text("nc: 3\n")
    args = ["train-detector", "--data", str(tmp_path / "data.yaml"), "--out", str(tmp_path)]
    for option in ("--eval-synth", "--eval-coco"):
        result = runner.invoke(app, [*args, option, str(tmp_path / "nowhere")])
        assert result.exit_code == 2, result.output
        assert "nowhere" in result.output


def test_train_ann_writes_where_it_is_told_and_nowhere_by_default(tmp_path, monkeypatch):
    import roverpipeline.flows.train_ann

    seen = {}

    def flow(store, out, training_set, variants, rig_id):
        seen.update(store=store, out=out, variants=variants, rig_id=rig_id)
        return {}

    monkeypatch.setattr(roverpipeline.flows.train_ann, "train_networks", flow)
    result = runner.invoke(app, ["train-ann", "--store", str(tmp_path)])
    assert result.exit_code != 0 and "--out" in result.output and not seen
    args = ["train-ann", "--store", str(tmp_path), "--out", str(tmp_path / "run")]
    result = runner.invoke(app, [*args, "--variant", "physics", "--rig", "ab" * 32])
    assert result.exit_code == 0, result.output
    assert seen == {
        "store": str(tmp_path),
        "out": str(tmp_path / "run"),
        "variants": ("physics",),
        "rig_id": "ab" * 32,
    }


def test_convert_coco_reports_what_it_did(tmp_path):
    from test_detector_dataset import write_split

    write_split(tmp_path / "coco", "train", [(4, [10, 10, 20, 10]), (5, [0, 0, 9, 9])])
    result = runner.invoke(
        app, ["convert-coco", "--coco", str(tmp_path / "coco"), "--out", str(tmp_path / "yolo")]
    )
    assert result.exit_code == 0, result.output
    assert (
        "train: 1 images" in result.output
        and "1 rock" in result.output
        and "rocky region" in result.output
    )
    missing = runner.invoke(
        app, ["convert-coco", "--coco", str(tmp_path / "nope"), "--out", str(tmp_path / "y")]
    )
    assert missing.exit_code == 2


def test_train_detector_passes_learning_rate_warm_up_and_augmentation_to_the_flow(
    tmp_path, monkeypatch
):
    import roverpipeline.flows.train_detector

    seen = {}

    def flow(data, out, conf, eval_synth, eval_coco):
        seen.update(conf)
        scores = {"map50": 0.5, "map50_95": 0.25, "precision": 0.0, "recall": None}
        return {"weights": "w.pt", "onnx": "w.onnx", "metrics": {}, "scores": {"real": scores}}

    monkeypatch.setattr(roverpipeline.flows.train_detector, "train_detector", flow)
    (tmp_path / "data.yaml").write_text("nc: 3\n")
    args = ["train-detector", "--data", str(tmp_path / "data.yaml"), "--out", str(tmp_path)]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    assert seen["lr0"] == 0.001  # the paper's
    assert seen["close_mosaic"] == 10  # Ultralytics' own
    assert seen["degrees"] == 0.0  # a turned flat box grows
    assert seen["scale"] == 0.6
    assert "real: mAP50 0.500, mAP50-95 0.250, precision 0.000, recall -" in result.output
    warm_up = ["--warmup-epochs", "1", "--warmup-bias-lr", "0.001", "--lr0", "0.0004"]
    result = runner.invoke(
        app, [*args, *warm_up, "--close-mosaic", "4", "--degrees", "5", "--scale", "0.3"]
    )
    assert result.exit_code == 0, result.output
    assert (seen["warmup_epochs"], seen["warmup_bias_lr"], seen["lr0"]) == (1.0, 0.001, 0.0004)
    assert seen["close_mosaic"] == 4
    assert seen["degrees"] == 5.0
    assert seen["scale"] == 0.3


def test_a_command_missing_the_train_extra_says_how_to_install_it(capsys):
    import typer

    from roverpipeline.cli.common import require_train_extra

    require_train_extra("train-ann", "json")  # installed: nothing happens
    with pytest.raises(typer.Exit) as ended:
        require_train_extra("train-ann", "json", "no_such_module_here")
    assert ended.value.exit_code == 2
    said = " ".join(capsys.readouterr().out.split())
    assert "train-ann needs no_such_module_here, from the [train] extra" in said
    assert "scripts/bootstrap test,train (or pip install -e '.[train]')" in said


def test_nightly_progress_bars_name_what_they_count():
    from roverpipeline.cli.run import progress_label

    assert progress_label("ingest") == "ingest: labels"
    assert [progress_label(s) for s in ("enhance", "detect")] == ["enhance: pairs", "detect: pairs"]


def test_train_detector_defaults_are_the_training_configs():
    import inspect

    from roverpipeline.cli.train import train_detector
    from roverpipeline.training.train_detector import DetectorTrainConfig

    conf = DetectorTrainConfig()
    options = inspect.signature(train_detector).parameters
    shared = set(options) & set(vars(conf))
    assert {"epochs", "lr0", "close_mosaic", "degrees", "scale", "patience"} <= shared
    assert {name: options[name].default for name in shared} == {
        name: getattr(conf, name) for name in shared
    }


def _defaults(command) -> dict:
    import inspect

    return {name: p.default for name, p in inspect.signature(command).parameters.items()}


def test_run_defaults_are_the_pipeline_configs():
    from roverpipeline.cli.run import nightly, perceive
    from rovervision.archive.pairing import DEFAULT_WINDOW_S
    from rovervision.detect import DetectorConfig

    assert _defaults(nightly)["pair_window_s"] == DEFAULT_WINDOW_S
    assert _defaults(perceive)["threads"] == DetectorConfig().threads  # the onboard detector's
    shown = runner.invoke(app, ["nightly", "--help"], terminal_width=200)
    assert f"[default: {DEFAULT_WINDOW_S}]" in shown.output


def test_demo_pairs_with_the_pipeline_window(tmp_path, monkeypatch):
    import roverpipeline.cli.run
    from rovervision.archive.pairing import DEFAULT_WINDOW_S

    (tmp_path / "drop" / "nav").mkdir(parents=True)
    (tmp_path / "drop" / "nav" / "bundle.xml").write_text("")  # an existing drop: no rendering
    seen = {}

    def run_nightly(drop, store, pair_window_s):
        seen["pair_window_s"] = pair_window_s
        raise RuntimeError("stop here")

    monkeypatch.setattr(roverpipeline.cli.run, "run_nightly", run_nightly)
    result = runner.invoke(app, ["demo", "--out", str(tmp_path)])
    assert result.exit_code == 1 and "stop here" in result.output
    assert seen == {"pair_window_s": DEFAULT_WINDOW_S}


def test_synth_defaults_are_the_synth_options():
    from dataclasses import fields

    from roverpipeline.cli.data import synth
    from roverpipeline.synth.generate import SynthOptions

    options, defaults = SynthOptions(), _defaults(synth)
    shared = [f.name for f in fields(SynthOptions) if f.name in defaults]
    assert shared == ["sites", "frames", "seed", "size", "rig", "supersample", "preview"]
    assert {name: defaults[name] for name in shared} == {
        name: getattr(options, name) for name in shared
    }


def test_eval_detector_defaults_are_the_detect_stage(tmp_path, monkeypatch):
    import roverpipeline.training.eval_detector
    from roverpipeline.cli.evaluate import eval_detector
    from roverpipeline.tasks.detect import DetectConfig
    from rovervision.detect import DetectorConfig

    defaults = _defaults(eval_detector)
    assert defaults["score_threshold"] == DetectorConfig().score_threshold
    assert defaults["iou"] == DetectorConfig().iou_threshold
    seen = []

    def evaluate_model(model, images, *, threads, **kwargs):
        seen.append(threads)
        raise ValueError("stop here")

    monkeypatch.setattr(roverpipeline.training.eval_detector, "coco_images", lambda folder: [])
    monkeypatch.setattr(roverpipeline.training.eval_detector, "evaluate_model", evaluate_model)
    args = ["eval-detector", "--coco", str(tmp_path), "--json", str(tmp_path / "x.json")]
    assert runner.invoke(app, args).exit_code == 2
    assert runner.invoke(app, [*args, "--threads", "5"]).exit_code == 2
    assert seen == [DetectConfig().detector.threads, 5]


def test_help_imports_no_heavy_dependency():
    """`rover-vision --help` and each command's help answer at once: Prefect, the flows, Open3D
    (roverpipeline.synth.generate) and torch load only when a command that needs them runs."""
    heavy = (
        "prefect",
        "roverpipeline.flows",
        "open3d",
        "roverpipeline.synth.generate",
        "torch",
        "ultralytics",
    )
    probe = (
        "import sys\n"
        "import roverpipeline.cli.main\n"
        "for args in (['--help'], ['synth', '--help'], ['train-detector', '--help']):\n"
        "    try:\n"
        "        roverpipeline.cli.main.app(args, prog_name='rover-vision')\n"
        "    except SystemExit:\n"
        "        pass\n"
        f"print(sorted(m for m in sys.modules if m.split('.')[0] in {heavy!r} or m in {heavy!r}))"
    )
    result = subprocess.run(
        [sys.executable, "-c", probe],
        capture_output=True,
        text=True,
        check=True,
        cwd=Path(__file__).resolve().parents[1],
    )
    assert result.stdout.strip().splitlines()[-1] == "[]"


# wrong arguments are told at once: one line, exit status 2, before Prefect or a flow loads


def _wrong_arguments(tmp_path: Path) -> dict[str, tuple[str, str]]:
    """(drop, store) of each kind of mistake, and the path the message must name."""
    drop = tmp_path / "drop"
    (drop / "deep" / "er").mkdir(parents=True)
    (drop / "deep" / "er" / "a.IMG").write_bytes(b"x")  # no nav/: any folder with a file is a drop
    (tmp_path / "a-file").write_text("not a folder")
    (tmp_path / "empty").mkdir()
    store = str(tmp_path / "store")
    return {
        "missing drop": (str(tmp_path / "no-such-drop"), store),
        "drop is a file": (str(tmp_path / "a-file"), store),
        "empty drop": (str(tmp_path / "empty"), store),
        "store is a file": (str(drop), str(tmp_path / "a-file")),
    }


def _one_line_error(output: str, path: str) -> str:
    lines = output.strip().splitlines()
    assert len(lines) == 1, output
    assert lines[0].startswith("error: ") and path in lines[0], output
    assert "Traceback" not in output
    return lines[0]


# what a wrong argument must not have loaded or started: Prefect (about 1.5 s) and its server,
# the flows and their stages, the store, Open3D, torch
HEAVY = (
    "prefect",
    "uvicorn",
    "roverpipeline.flows",
    "roverpipeline.tasks",
    "roverpipeline.storage",
    "pyarrow",
    "open3d",
    "torch",
)


@pytest.mark.parametrize("command", ["nightly", "depth"])
@pytest.mark.parametrize(
    "mistake", ["missing drop", "drop is a file", "empty drop", "store is a file"]
)
def test_a_wrong_drop_or_store_is_one_line_at_once(tmp_path, command, mistake):
    """At once: the check comes before anything slow is loaded or started (it took about 0.3 s
    here, Prefect's import alone 1.5 s), which the modules loaded tell whatever the machine's
    speed; and it starts no Prefect server (none in the process, no PREFECT_HOME made)."""
    drop, store = _wrong_arguments(tmp_path)[mistake]
    named = store if mistake == "store is a file" else drop
    modules = tmp_path / "modules.json"
    home = tmp_path / "prefect-home"
    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_")}
    result = subprocess.run(
        [sys.executable, "-c", MODULES_AT_EXIT, str(modules), command, drop, "--store", store],
        capture_output=True,
        text=True,
        check=False,
        timeout=60,
        cwd=Path(__file__).resolve().parents[1],
        env={**env, "PREFECT_HOME": str(home)},
    )
    assert result.returncode == 2, result.stdout + result.stderr
    line = _one_line_error(result.stdout + result.stderr, named)
    assert "; " in line  # what is wrong; what to do
    loaded = json.loads(modules.read_text())
    assert [m for m in loaded if any(m == h or m.startswith(f"{h}.") for h in HEAVY)] == []
    assert "roverpipeline.cli.main" in loaded  # the probe ran the command
    assert not home.exists(), "a Prefect server was started"
    assert not (tmp_path / "store").exists()


def test_every_command_taking_a_drop_or_store_checks_it_first(tmp_path):
    """In-process: the checks come before any flow is imported or run."""
    cases = _wrong_arguments(tmp_path)
    truth = tmp_path / "truth"
    truth.mkdir()
    (truth / "options.json").write_text("{}")
    json_out = str(tmp_path / "out" / "x.json")
    for mistake, (drop, store) in cases.items():
        named = store if mistake == "store is a file" else drop
        for args in (
            ["build-training-set", "--drop", drop, "--store", store],
            ["eval-depth", "--drop", drop, "--truth", str(truth), "--store", store],
            ["eval-distances", "--drop", drop, "--truth", str(truth), "--store", store],
        ):
            result = runner.invoke(app, [*args, "--json", json_out] if "eval" in args[0] else args)
            assert result.exit_code == 2, (args, result.output)
            _one_line_error(result.output, named)
    drop = cases["store is a file"][0]
    a_file, nowhere = str(tmp_path / "a-file"), str(tmp_path / "no-store")
    for args, named in (
        (["store", "catalog", a_file], a_file),
        (["store", "quarantine", nowhere], nowhere),
        (["store", "models", f"{a_file}/below"], f"{a_file}/below"),
        (["train-ann", "--store", nowhere, "--out", str(tmp_path / "run")], nowhere),
        (["demo", "--out", a_file], a_file),
        (["nightly", drop, "--store", f"{a_file}/store"], f"{a_file}/store"),
        (["nightly", "s3://", "--store", str(tmp_path / "store")], "s3://"),
        (["nightly", drop, "--store", "ftp://host/store"], "ftp://host/store"),
        (
            ["eval-distances", "--drop", drop, "--truth", str(truth), "--store", "s3://b/p"]
            + ["--json", str(tmp_path)],
            str(tmp_path),
        ),
    ):
        if args[0] == "train-ann" and any(
            importlib.util.find_spec(name) is None for name in ("torch", "onnx")
        ):
            continue  # it asks for the [train] extra first
        result = runner.invoke(app, args)
        assert result.exit_code == 2, (args, result.output)
        _one_line_error(result.output, named)
    assert not (tmp_path / "store").exists()


def test_checks_pass_what_is_right_and_name_what_is_not(tmp_path):
    import typer

    from roverpipeline.cli import checks

    drop = tmp_path / "drop"
    (drop / "a" / "b").mkdir(parents=True)
    (drop / "a" / "b" / "label.xml").write_text("")
    checks.check_drop(str(drop))
    checks.check_drop(drop.as_uri())
    checks.check_drop("s3://bucket/some/drop")  # syntax only: no network
    checks.check_store(str(tmp_path / "new" / "store"))  # made by the run
    checks.check_store(str(drop))
    checks.check_store("s3://bucket")
    checks.check_output_file(tmp_path / "eval" / "x.json", "--json")
    (drop / "a" / "loop").symlink_to(drop)  # a walk that follows links must end
    (tmp_path / "empty" / "sub").mkdir(parents=True)
    (tmp_path / "empty" / "sub" / "loop").symlink_to(tmp_path / "empty")
    reading = functools.partial(checks.check_store, must_exist=True)
    for check, uri in (
        (checks.check_drop, str(tmp_path / "empty")),  # only folders below, and a link loop
        (checks.check_drop, "s3:///prefix"),
        (checks.check_drop, "s3://bucket/drop?endpoint=x"),
        (checks.check_drop, "file://elsewhere/drop"),
        (checks.check_drop, ""),
        (checks.check_store, str(drop / "a" / "b" / "label.xml")),
        (reading, str(tmp_path / "not-yet")),
    ):
        with pytest.raises(typer.Exit) as ended:
            check(uri)
        assert ended.value.exit_code == 2


@pytest.mark.skipif(
    not hasattr(os, "geteuid") or os.geteuid() == 0, reason="root reads and writes anything"
)
def test_unreadable_drops_and_unwritable_stores_are_named(tmp_path):
    drop, locked = tmp_path / "drop", tmp_path / "locked"
    (drop / "nav").mkdir(parents=True)
    (drop / "nav" / "x.png").write_bytes(b"")
    locked.mkdir()
    try:
        drop.chmod(0o300)  # no read
        locked.chmod(0o500)  # no write
        unreadable = runner.invoke(app, ["nightly", str(drop), "--store", str(tmp_path / "s")])
        assert unreadable.exit_code == 2
        assert "may not read" in _one_line_error(unreadable.output, str(drop))
        drop.chmod(0o700)
        (drop / "nav").chmod(0o000)
        hidden = runner.invoke(app, ["nightly", str(drop), "--store", str(tmp_path / "s")])
        assert hidden.exit_code == 2 and "no readable file" in hidden.output
        (drop / "nav").chmod(0o700)
        store = str(locked / "store")
        unwritable = runner.invoke(app, ["nightly", str(drop), "--store", store])
        assert unwritable.exit_code == 2
        assert "may not write" in _one_line_error(unwritable.output, store)
    finally:
        for folder in (drop / "nav", drop, locked):
            folder.chmod(0o700)


def test_permissions_as_the_checks_see_them(tmp_path, monkeypatch):
    """The same as the test above, where the tests run as root: os.access and os.scandir
    answer as for a user without the rights."""
    from roverpipeline.cli import checks

    drop, locked = tmp_path / "drop", tmp_path / "locked"
    (drop / "nav").mkdir(parents=True)
    (drop / "nav" / "x.png").write_bytes(b"")
    locked.mkdir()
    denied: set[str] = set()
    access, scandir = os.access, os.scandir

    def no_access(path, mode):
        return str(path) not in denied and access(path, mode)

    def no_listing(path):
        if str(path) in denied:
            raise PermissionError(13, "Permission denied", str(path))
        return scandir(path)

    monkeypatch.setattr(checks.os, "access", no_access)
    monkeypatch.setattr(checks.os, "scandir", no_listing)
    store = str(tmp_path / "s")
    denied.add(str(drop))
    unreadable = runner.invoke(app, ["nightly", str(drop), "--store", store])
    assert unreadable.exit_code == 2
    assert "may not read" in _one_line_error(unreadable.output, str(drop))
    denied = {str(drop / "nav"), str(locked)}
    hidden = runner.invoke(app, ["nightly", str(drop), "--store", store])
    assert hidden.exit_code == 2
    assert "no readable file" in _one_line_error(hidden.output, str(drop))
    denied = {str(locked)}
    unwritable = runner.invoke(app, ["nightly", str(drop), "--store", str(locked / "store")])
    assert unwritable.exit_code == 2
    assert "may not write" in _one_line_error(unwritable.output, str(locked / "store"))
    existing = runner.invoke(app, ["nightly", str(drop), "--store", str(locked)])
    assert existing.exit_code == 2 and "may not write" in existing.output
    unlisted = runner.invoke(app, ["store", "catalog", str(locked)])
    assert unlisted.exit_code == 2 and "may not read the store" in unlisted.output


# an unexpected error: one line and exit status 1, or its traceback with --debug

INDUCED = (
    "import sys, roverpipeline.storage\n"
    "def broken(uri, **options):\n"
    "    raise RuntimeError('induced [failure] in the store')\n"
    "roverpipeline.storage.open_store = broken\n"
    "sys.argv = ['rover-vision', *sys.argv[1:]]\n"
    "from roverpipeline.cli.main import main\n"
    "main()\n"
)


def test_an_unexpected_error_is_one_line_and_its_traceback_follows_debug(tmp_path):
    (tmp_path / "store").mkdir()
    command = [sys.executable, "-c", INDUCED]
    args = ["store", "catalog", str(tmp_path / "store")]
    cwd = Path(__file__).resolve().parents[1]
    plain = subprocess.run(
        [*command, *args], capture_output=True, text=True, cwd=cwd, timeout=60, check=False
    )
    assert plain.returncode == 1
    line = _one_line_error(plain.stdout + plain.stderr, "RuntimeError")
    assert line.startswith("error: RuntimeError: induced [failure] in the store")
    assert "--debug" in line
    debug = subprocess.run(
        [*command, "--debug", *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=60,
        check=False,
    )
    assert debug.returncode == 1
    assert "Traceback" in debug.stderr and "induced [failure] in the store" in debug.stderr
    assert "cli/store.py" in debug.stderr  # where it was raised from


def test_a_failed_run_is_one_line_and_debug_shows_its_traceback(tmp_path, monkeypatch):
    import roverpipeline.cli.run

    def run_nightly(*args):
        raise KeyError("no such product")

    monkeypatch.setattr(roverpipeline.cli.run, "run_nightly", run_nightly)
    drop, _ = _wrong_arguments(tmp_path)["store is a file"]
    args = ["nightly", drop, "--store", str(tmp_path / "store")]
    failed = runner.invoke(app, args)
    assert failed.exit_code == 1
    assert failed.output.strip() == "nightly run failed: KeyError: 'no such product'"
    debug = runner.invoke(app, ["--debug", *args])
    assert debug.exit_code == 1 and isinstance(debug.exception, KeyError)
    again = runner.invoke(app, args)  # --debug holds for its own run only
    assert again.exit_code == 1 and not isinstance(again.exception, KeyError)


def test_a_wrong_argument_loads_neither_prefect_nor_pyarrow(tmp_path):
    probe = (
        "import sys\n"
        "import roverpipeline.cli.main\n"
        "try:\n"
        f"    roverpipeline.cli.main.app(['nightly', {str(tmp_path / 'none')!r}, '--store', 's'])\n"
        "except SystemExit as ended:\n"
        "    print(ended.code)\n"
        f"heavy = {HEAVY!r}\n"
        "print(sorted(m for m in sys.modules if any(m == h or m.startswith(h + '.') for h in heavy)))"
    )
    result = subprocess.run(
        [sys.executable, "-c", probe],
        capture_output=True,
        text=True,
        check=True,
        cwd=Path(__file__).resolve().parents[1],
    )
    assert result.stdout.strip().splitlines()[-2:] == ["2", "[]"]
