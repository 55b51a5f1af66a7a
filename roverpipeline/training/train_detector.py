"""Training the detector: YOLO11n from its model yaml (no pretrained weights), offline, on
every core, exported to ONNX with its class names and input size in the metadata.

Training runs in a child process (`python -m roverpipeline.training.yolo_worker`) whose environment is set
before Ultralytics is imported: it would otherwise pin torch to one thread, look for a font
on GitHub and try to install packages. Ultralytics is AGPL-3.0 and is needed only here;
the inference path reads the ONNX file with onnxruntime and never imports it.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from pathlib import Path


@dataclass(frozen=True)
class DetectorTrainConfig:
    """The training run (the paper's settings: imgsz 480, batch 16, lr0 0.001)."""

    model: str = "yolo11n.yaml"
    imgsz: int = 480
    epochs: int = 100
    batch: int = 16
    lr0: float = 0.001
    # named, so that lr0 holds: Ultralytics' "auto" ignores lr0 and picks SGD at 0.01 for
    # runs of over 10,000 iterations
    optimizer: str = "AdamW"
    patience: int = 15
    nbs: int = 16  # nominal batch: 16 = one optimiser step per batch (64 gives 4x fewer)
    seed: int = 0
    threads: int = field(default_factory=lambda: os.cpu_count() or 1)  # every core
    device: str = "cpu"  # "0" for the first GPU, where one is lent
    # aggressive augmentation: lunar frames differ in sun angle, exposure and scale
    mosaic: float = 1.0
    # no rotation: a turned box is the bounding box of the turned one, so the flat crater
    # streaks get boxes too tall (10 degrees: a median 1.17 times the true height; none: 1.00)
    degrees: float = 0.0
    translate: float = 0.2
    scale: float = 0.6
    fliplr: float = 0.5
    hsv_v: float = 0.5
    # the last epochs train without mosaic (Ultralytics' default 10); under `hours` they are
    # counted from the epochs it expects after the first, so a short run may have mosaic for 1
    close_mosaic: int = 10
    hours: float | None = None  # stop after this much training time (Ultralytics' time=)
    # Ultralytics' warm-up: lr from 0 and bias lr from 0.1 down to lr0 over 3 epochs, made for
    # random weights; from our own weights the bias spike undoes the first epochs (about 0.1
    # mAP50 lost in them), so a run that goes on from trained weights uses less.
    warmup_epochs: float = 3.0
    warmup_bias_lr: float = 0.1
    resume_from: str | None = None  # a last.pt to go on from, schedule and all
    init_weights: str | None = None  # a .pt to start a new schedule from (our own pre-training)


@dataclass(frozen=True)
class TrainResult:
    """Where the run put its weights and ONNX export, and its final validation scores."""

    weights: Path
    onnx: Path
    metrics: dict[str, float]
    network_attempts: list[str]
    torch_threads: int


def worker_environment(config_dir: Path, threads: int, deny_network: bool) -> dict[str, str]:
    """The environment of the training process: threads, offline Ultralytics, private settings."""
    env = dict(os.environ)
    env.update(
        OMP_NUM_THREADS=str(threads),
        MKL_NUM_THREADS=str(threads),
        YOLO_CONFIG_DIR=str(config_dir),
        YOLO_OFFLINE="1",
        YOLO_AUTOINSTALL="false",
        MPLCONFIGDIR=str(config_dir / "matplotlib"),
    )
    if deny_network:
        env["ROVER_VISION_DENY_NETWORK"] = "1"
    return env


def _tail(path: Path, size: int) -> str:
    with path.open("rb") as log:
        log.seek(max(0, path.stat().st_size - size))
        return log.read().decode(errors="replace")


def train(
    conf: DetectorTrainConfig, data_yaml: Path, out_dir: Path, *, deny_network: bool = True
) -> TrainResult:
    """Train on `data_yaml` into `out_dir` and export the best weights to ONNX."""
    out_dir = Path(out_dir).absolute()
    out_dir.mkdir(parents=True, exist_ok=True)
    request = out_dir / "request.json"
    request.write_text(
        json.dumps(
            {"conf": asdict(conf), "data": str(Path(data_yaml).absolute()), "out": str(out_dir)}
        )
    )
    env = worker_environment(out_dir / "ultralytics-config", conf.threads, deny_network)
    log = out_dir / "worker.log"  # Ultralytics' own output, to follow while it trains
    with log.open("a") as sink:  # a run going on in the same folder adds to it
        sink.write(
            f"--- rover-vision train-detector worker, {datetime.now(timezone.utc):%Y-%m-%d %H:%M:%S} UTC\n"
        )
        sink.flush()
        completed = subprocess.run(
            [sys.executable, "-m", "roverpipeline.training.yolo_worker", str(request)],
            env=env,
            stdout=sink,
            stderr=subprocess.STDOUT,
            check=False,
        )
    result_file = out_dir / "result.json"
    if completed.returncode != 0 or not result_file.exists():
        tail = _tail(log, 3000)
        raise RuntimeError(
            f"detector training failed (exit {completed.returncode}; whole log: {log}):\n{tail}"
        )
    result = json.loads(result_file.read_text())
    return TrainResult(
        weights=Path(result["weights"]),
        onnx=Path(result["onnx"]),
        metrics=result["metrics"],
        network_attempts=result["network_attempts"],
        torch_threads=result["torch_threads"],
    )
