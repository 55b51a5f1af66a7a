"""Adapting the monocular network to real frames: the shipped network fine-tuned with real
stereo maps as its targets, beside synthetic frames it keeps seeing so it does not forget them.

Real pairs have no ground truth, but their confident stereo pixels (band within 2 % of range)
are a target as good as the rig: for each real left image the target is the inverse axial
depth of those pixels, NaN elsewhere (the sky, the far field, what stereo missed), which the
scale-and-shift-invariant loss of `training.train_mono` already ignores. The real pairs are
Mars 2020 NavCam pairs in the raw-image feed's layout (a PNG and its JSON record per eye, one
pair per folder or all in one flat folder); the feed's CAHVORE models are the pair's rig.

The shipped ONNX file holds the network with BatchNorm folded into its convolutions, so it is
loaded into `MonoDepthNet(batch_norm=False)`, convolution by convolution in graph order, and
fine-tuned in that form (no BatchNorm statistics to drift on a few real images).

    python -m roverpipeline.training.adapt_mono --real ../shared/realdata/m2020_navcam_pairs/sol0718_* ... \
        --val-real ../shared/realdata/m2020_navcam_pairs/sol1176_* --out depth-mono-real.onnx
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import onnx
import torch
from onnx import numpy_helper
from torch import nn

from roverpipeline.training.mono_data import (
    MonoSet,
    inverse_axial_depth,
    network_image,
    render_drop,
    resize_valid,
)
from roverpipeline.training.train_mono import (
    MonoConfig,
    MonoDepthNet,
    drop_examples,
    predict_set_onnx,
    score_set,
    train,
)
from rovervision.camera import StereoRig, parse_component_list
from rovervision.depth.mono_net import shipped_path
from rovervision.depth.stereo import StereoDepth
from rovervision.enhance import clahe

SURE_SHARE = 0.02  # a stereo pixel whose band is within this share of its range is a target


def shipped_network(path: Path, conf: MonoConfig) -> MonoDepthNet:
    """The network of an exported ONNX file, as a BatchNorm-free MonoDepthNet to train."""
    graph = onnx.load(str(path)).graph
    weights = {i.name: numpy_helper.to_array(i) for i in graph.initializer}
    convs = [n for n in graph.node if n.op_type == "Conv"]
    model = MonoDepthNet(conf.input_size, conf.widths, batch_norm=False)
    # in the order the forward pass runs them, as the graph lists them
    blocks = [*model.down]
    for lateral, fuse in zip(model.lateral, model.fuse):
        blocks += [lateral, fuse]
    modules = [m for b in [*blocks, model.head] for m in b.modules() if isinstance(m, nn.Conv2d)]
    if len(convs) != len(modules):
        raise ValueError(f"{path}: {len(convs)} convolutions, the network has {len(modules)}")
    with torch.no_grad():
        for node, module in zip(convs, modules):
            weight, bias = (weights[name] for name in node.input[1:3])
            if weight.shape != tuple(module.weight.shape):
                raise ValueError(
                    f"{path}: {node.name} is {weight.shape}, not {module.weight.shape}"
                )
            module.weight.copy_(torch.from_numpy(weight.copy()))
            module.bias.copy_(torch.from_numpy(bias.copy()))
    return model


def _feed_pair(folder: Path) -> dict[str, tuple[np.ndarray, object]]:
    """side -> (grey image, model) of the one pair a feed folder holds."""
    pair = {}
    for label in sorted(folder.glob("*.json")):
        record = json.loads(label.read_text())
        camera = record.get("camera", {})
        side = "left" if "LEFT" in camera.get("instrument", "") else "right"
        image = cv2.imread(str(label.with_suffix(".png")), cv2.IMREAD_COLOR)
        if image is None:
            raise ValueError(f"{label.with_suffix('.png')}: missing or not an image")
        grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        model = parse_component_list(
            camera["camera_model_component_list"],
            units="m",
            image_size=(grey.shape[1], grey.shape[0]),
            source=str(label),
        )
        pair[side] = (grey, model)
    if set(pair) != {"left", "right"}:
        raise ValueError(f"{folder}: not one left and one right feed record")
    return pair


def real_examples(folders: list[Path], size: int) -> MonoSet:
    """One example per real pair: its left image and its confident stereo pixels."""
    images, inverse, ranges, ids = [], [], [], []
    for folder in folders:
        pair = _feed_pair(folder)
        (left, model), (right, right_model) = pair["left"], pair["right"]
        stereo = StereoDepth(StereoRig(model, right_model)).range_map(clahe(left), clahe(right))
        with np.errstate(invalid="ignore"):
            sure = stereo.valid & (stereo.error_m <= SURE_SHARE * stereo.range_m)
        target = np.where(sure, stereo.range_m, np.nan)
        images.append(network_image(left, size))
        inverse.append(resize_valid(inverse_axial_depth(target, model), size))
        ranges.append(resize_valid(target, size))
        ids.append(folder.name)
    return MonoSet(np.stack(images), np.stack(inverse), np.stack(ranges), tuple(ids))


def _repeat(data: MonoSet, times: int) -> MonoSet:
    return MonoSet.concat([data] * max(1, times))


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(
        prog="python -m roverpipeline.training.adapt_mono", description=__doc__
    )
    parser.add_argument("--real", type=Path, nargs="+", required=True, help="real pair folders")
    parser.add_argument("--val-real", type=Path, nargs="+", required=True)
    parser.add_argument("--out", type=Path, required=True, help="the ONNX file to write")
    parser.add_argument("--start", type=Path, default=None, help="default: the shipped file")
    parser.add_argument("--replay-seed", type=int, default=101, help="synthetic frames kept")
    parser.add_argument("--replay-sites", type=int, default=4)
    parser.add_argument("--test-seed", type=int, default=106, help="the shipped card's test")
    parser.add_argument("--repeat-real", type=int, default=4, help="real images per epoch, x")
    parser.add_argument(
        "--drops", type=Path, default=Path(tempfile.gettempdir()) / "rover-vision-mono-drops"
    )
    parser.add_argument("--hours", type=float, default=0.25)
    parser.add_argument("--epochs", type=int, default=20)
    parser.add_argument("--lr", type=float, default=2e-4)
    parser.add_argument("--report", type=Path, help="write the report (JSON) here")
    args = parser.parse_args(argv)
    conf = replace(MonoConfig(), epochs=args.epochs, hours=args.hours, lr=args.lr, patience=5)
    start_file = args.start or shipped_path()
    begin = time.perf_counter()
    real = real_examples(args.real, conf.input_size)
    val = real_examples(args.val_real, conf.input_size)
    replay = drop_examples(render_drop(args.drops, args.replay_seed, args.replay_sites, 4)[0], 384)
    test = drop_examples(render_drop(args.drops, args.test_seed, 4, 4)[0], conf.input_size)
    data_s = time.perf_counter() - begin
    described = (
        f"fine-tuned from {start_file.name} on {len(real)} real Mars 2020 NavCam left images "
        f"({', '.join(real.product_ids)}; targets their confident stereo pixels) x"
        f"{args.repeat_real}, with {len(replay)} synthetic images of seed {args.replay_seed}; "
        f"validated on real {', '.join(val.product_ids)}"
    )
    before = {
        "real_val": score_set(predict_set_onnx(start_file, val), val),
        "synthetic_test": score_set(predict_set_onnx(start_file, test), test),
    }
    result = train(
        conf,
        MonoSet.concat([_repeat(real, args.repeat_real), replay]),
        val,
        args.out,
        described,
        start_from=shipped_network(start_file, conf),
    )
    after = {
        "real_val": score_set(predict_set_onnx(args.out, val), val),
        "synthetic_test": score_set(predict_set_onnx(args.out, test), test),
    }
    report = {
        "start": str(start_file.name),
        "described": described,
        "data_seconds": round(data_s, 1),
        "training_seconds": round(result.seconds, 1),
        "epochs": result.epochs,
        "best_epoch": result.best_epoch,
        "before": before,
        "after": after,
        "history": result.history,
    }
    text = json.dumps(report, indent=2, default=float)
    if args.report:
        args.report.write_text(text + "\n")
    print(text)
    return report


if __name__ == "__main__":
    main()
