"""The training process of training.train_detector: `python -m roverpipeline.training.yolo_worker REQUEST.json`.

Its environment (threads, offline switches, a private settings folder) was set by the
parent before this interpreter started; here, before Ultralytics is imported, it blocks and
records any connection to a host other than loopback (when asked to), puts a font where
Ultralytics looks for one (else it downloads Arial.ttf), and lifts Ultralytics' one-thread
default on the CPU.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
from pathlib import Path

LOOPBACK = ("127.0.0.1", "::1", "localhost")
_attempts: list[str] = []


def _deny_network(event: str, args: tuple) -> None:
    if event == "socket.getaddrinfo":
        host = args[0]
    elif event == "socket.connect" and isinstance(args[1], tuple):  # not a local Unix socket
        host = args[1][0]
    else:
        return
    host = host.decode() if isinstance(host, bytes) else str(host)
    if host not in LOOPBACK:
        _attempts.append(f"{event} {host}")
        raise OSError(f"network access to {host} refused: training runs offline")


def _place_font(config_dir: Path) -> None:
    import matplotlib

    font = Path(matplotlib.get_data_path()) / "fonts" / "ttf" / "DejaVuSans.ttf"
    target = config_dir / "Ultralytics" / "Arial.ttf"
    target.parent.mkdir(parents=True, exist_ok=True)
    if not target.exists():
        shutil.copyfile(font, target)


def _finish_export(onnx_path: Path) -> None:
    """Ultralytics writes the data.yaml path into the model's description: drop it, so a
    shipped model names no folder of the machine that trained it. Then the graph is
    rewritten to the form onnxruntime runs fast (same outputs): grey input, box decoding
    on the last axis."""
    import onnx

    from roverpipeline.training.detector_graph import fold_grey_input, rewrite_dfl_softmax

    model = onnx.load(str(onnx_path))
    for prop in model.metadata_props:
        if prop.key == "description":
            prop.value = "YOLO detector trained by rover-vision (training.train_detector)"
    fold_grey_input(model)
    rewrite_dfl_softmax(model)
    onnx.save(model, str(onnx_path))


def _names_only(value):
    """`value` with every absolute path in it cut to its last component."""
    if isinstance(value, dict):
        return {k: _names_only(v) for k, v in value.items()}
    if isinstance(value, str) and os.path.isabs(value):
        return os.path.basename(value.rstrip("/"))
    return value


def portable_checkpoint(weights: Path) -> None:
    """Ultralytics keeps the run's folders (data, project, save_dir, the starting weights,
    the git root) in its checkpoint: cut them to names, so a shipped .pt names no folder of
    the machine that trained it. The weights and everything else stay as they are."""
    import torch

    checkpoint = torch.load(weights, map_location="cpu", weights_only=False)
    for key in ("train_args", "git"):
        if isinstance(checkpoint.get(key), dict):
            checkpoint[key] = _names_only(checkpoint[key])
    for model in (checkpoint.get("model"), checkpoint.get("ema")):
        if model is None:
            continue
        if isinstance(getattr(model, "args", None), dict):
            model.args = _names_only(model.args)
        if isinstance(getattr(model, "pt_path", None), str):
            model.pt_path = _names_only(model.pt_path)
    torch.save(checkpoint, weights)


def main(request_path: str) -> None:
    request = json.loads(Path(request_path).read_text())
    conf, out = request["conf"], Path(request["out"])
    if os.environ.get("ROVER_VISION_DENY_NETWORK") == "1":
        sys.addaudithook(_deny_network)
    _place_font(Path(os.environ["YOLO_CONFIG_DIR"]))

    from ultralytics import YOLO
    from ultralytics.utils import torch_utils

    torch_utils.NUM_THREADS = conf["threads"]
    model = YOLO(conf["resume_from"] or conf["init_weights"] or conf["model"])
    model.train(
        data=request["data"],
        epochs=conf["epochs"],
        imgsz=conf["imgsz"],
        batch=conf["batch"],
        lr0=conf["lr0"],
        warmup_epochs=conf["warmup_epochs"],
        warmup_bias_lr=conf["warmup_bias_lr"],
        optimizer=conf["optimizer"],
        patience=conf["patience"],
        nbs=conf["nbs"],
        seed=conf["seed"],
        deterministic=True,
        device=conf["device"],
        workers=0,
        amp=False,
        plots=False,
        mosaic=conf["mosaic"],
        close_mosaic=conf["close_mosaic"],
        degrees=conf["degrees"],
        translate=conf["translate"],
        scale=conf["scale"],
        fliplr=conf["fliplr"],
        hsv_v=conf["hsv_v"],
        project=str(out),
        name="run",
        exist_ok=True,
        resume=bool(conf["resume_from"]),
        time=conf["hours"],
        verbose=False,
    )
    weights = out / "run" / "weights" / "best.pt"
    portable_checkpoint(weights)
    best = YOLO(str(weights))
    onnx = Path(best.export(format="onnx", imgsz=conf["imgsz"], simplify=True, dynamic=True))
    _finish_export(onnx)
    metrics = {
        k: float(v)
        for k, v in best.val(
            data=request["data"],
            imgsz=conf["imgsz"],
            plots=False,
            verbose=False,
            project=str(out),  # not runs/detect/ in whatever folder the command ran from
            name="val",
            exist_ok=True,
        ).results_dict.items()
    }
    import torch

    result = {
        "weights": str(weights),
        "onnx": str(onnx),
        "metrics": metrics,
        "network_attempts": _attempts,
        "torch_threads": torch.get_num_threads(),
    }
    (out / "result.json").write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main(sys.argv[1])
