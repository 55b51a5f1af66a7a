"""Training the monocular depth network (`models/depth-mono.onnx`) on synthetic drops.

The network: a compact U-Net on one grey channel (the CLAHE-enhanced image, [0, 1]), at a
fixed square input (384 x 384 shipped). Six levels (8/16/32/64/96/128 channels): down, two 3x3
conv-BatchNorm-ReLU per level and max-pooling between; up, a light decoder as in a feature
pyramid (1x1 conv to the finer width, bilinear upsampling, the skip added, one 3x3 conv), a
1x1 head and softplus: relative inverse depth, larger = nearer, known up to a scale and shift
(what `rovervision.depth.align` fits per frame to metric anchors). Beside the image the first
layer sees each pixel's row (-1 at the top, 1 at the bottom), made inside the graph: on a
NavCam looking down at the ground the row is much of the answer.

The loss is scale-and-shift invariant in inverse depth (MiDaS): per image the prediction is
aligned to the target inverse axial depth by median and mean absolute deviation (a positive
scale: a map that reverses depth is not rewarded), then the mean absolute residual relative to
the target (so a pixel counts by its relative depth error, as AbsRel does; inverse depths below
`far_inverse` weigh as that), plus a multi-scale gradient-matching term on that residual.
Horizontal flips are the only augmentation. AdamW with cosine decay over `epochs`, early
stopping on the validation AbsRel (the prediction fitted to the true range by least squares in
inverse depth over 1-10 m, as `training.eval_depth` scores a raw monocular map), and a
wall-clock cap. The best weights are exported to ONNX (batch dynamic, the input size fixed; the
resize to it is the runner's) with their metadata.

    python -m roverpipeline.training.train_mono --out models/depth-mono.onnx \
        --train-seeds 101 102 103 104 --train-sites 16 --val-seed 105 --test-seed 106 \
        --held-out-sites 4 --hours 0.75

Torch is needed here only (the [train] extra); inference reads the ONNX file.
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from roverpipeline.training.mono_data import MonoSet, describe, drop_examples, render_drop
from roverpipeline.training.onnx_export import export_onnx
from rovervision.depth.metrics import BANDS_M, MAIN_BAND_M, depth_scores, scale_shift_invariant

MODEL_KIND = "mono-depth"  # the metadata's rover_vision.model


@dataclass(frozen=True)
class MonoConfig:
    """The network and its training."""

    input_size: int = 384
    widths: tuple[int, ...] = (8, 16, 32, 64, 96, 128)
    lr: float = 1e-3
    weight_decay: float = 1e-4
    batch: int = 8
    epochs: int = 30  # the cosine decay's length, and the most epochs run
    patience: int = 6  # epochs without a better validation AbsRel before stopping
    hours: float = 0.75  # wall-clock cap on training (validation included)
    gradient_weight: float = 0.5
    gradient_scales: int = 4
    far_inverse: float = 0.05  # 1/m: pixels beyond 20 m weigh as 20 m
    seed: int = 0
    threads: int = 2

    def __post_init__(self) -> None:
        step = 2 ** (len(self.widths) - 1)
        if self.input_size % step:
            raise ValueError(f"input size {self.input_size} must be a multiple of {step}")


def _conv(cin: int, cout: int, kernel: int = 3, batch_norm: bool = True) -> list[nn.Module]:
    if not batch_norm:  # the exported graph's form: BatchNorm folded into the convolution
        return [nn.Conv2d(cin, cout, kernel, padding=kernel // 2), nn.ReLU(inplace=True)]
    return [
        nn.Conv2d(cin, cout, kernel, padding=kernel // 2, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    ]


class MonoDepthNet(nn.Module):
    """Grey image (B, 1, S, S) in [0, 1] -> relative inverse depth (B, 1, S, S), positive.

    Encoder: per level two 3x3 conv-BN-ReLU, max-pooling between levels. Decoder (light, as
    in a feature pyramid): the coarser map is brought to the finer level's width by a 1x1
    conv-BN-ReLU, upsampled bilinearly, added to that level's skip, then one 3x3 conv-BN-ReLU.
    """

    def __init__(self, size: int, widths: tuple[int, ...], batch_norm: bool = True) -> None:
        super().__init__()
        self.register_buffer("rows", torch.linspace(-1.0, 1.0, size).view(1, 1, size, 1))
        ins = (2, *widths[:-1])
        bn = batch_norm
        self.down = nn.ModuleList(
            nn.Sequential(*_conv(cin, cout, batch_norm=bn), *_conv(cout, cout, batch_norm=bn))
            for cin, cout in zip(ins, widths)
        )
        fine = range(len(widths) - 2, -1, -1)
        self.lateral = nn.ModuleList(
            nn.Sequential(*_conv(widths[i + 1], widths[i], 1, batch_norm=bn)) for i in fine
        )
        self.fuse = nn.ModuleList(
            nn.Sequential(*_conv(widths[i], widths[i], batch_norm=bn)) for i in fine
        )
        self.head = nn.Conv2d(widths[0], 1, 1)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        x = (image - 0.5) / 0.25
        x = torch.cat([x, self.rows.expand_as(x)], dim=1)
        skips = []
        for k, block in enumerate(self.down):
            if k:
                x = F.max_pool2d(x, 2)
            x = block(x)
            skips.append(x)
        for lateral, fuse, skip in zip(self.lateral, self.fuse, reversed(skips[:-1])):
            x = F.interpolate(lateral(x), scale_factor=2.0, mode="bilinear", align_corners=False)
            x = fuse(x + skip)
        return F.softplus(self.head(x))


def parameter_count(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def ssi_loss(predicted: torch.Tensor, target: torch.Tensor, conf: MonoConfig) -> torch.Tensor:
    """Scale-and-shift-invariant loss of (B, 1, H, W) maps; target NaN where there is none."""
    valid = torch.isfinite(target)
    b = predicted.shape[0]
    p = predicted.reshape(b, -1)
    y = target.reshape(b, -1)
    m = valid.reshape(b, -1)
    nan = torch.full_like(p, float("nan"))
    p_valid = torch.where(m, p, nan)
    # an image with no valid pixel has NaN statistics: zeroed, it adds nothing (and no NaN)
    p_med = p_valid.nanmedian(dim=1, keepdim=True).values.nan_to_num()
    p_dev = (p_valid - p_med).abs().nanmean(dim=1, keepdim=True).nan_to_num() + 1e-6
    y_med = y.nanmedian(dim=1, keepdim=True).values.nan_to_num()
    y_dev = (y - y_med).abs().nanmean(dim=1, keepdim=True).nan_to_num()
    aligned = (p - p_med) / p_dev * y_dev + y_med
    y_safe = torch.where(m, y, torch.zeros_like(y))
    weight = 1.0 / torch.clamp(y_safe, min=conf.far_inverse)
    relative = torch.where(m, (aligned - y_safe) * weight, torch.zeros_like(p))
    count = m.sum(dim=1).clamp(min=1)
    loss = (relative.abs().sum(dim=1) / count).mean()
    if conf.gradient_weight:
        r = relative.reshape(predicted.shape)
        mask = valid.to(r.dtype)
        grad = r.new_zeros(())
        for scale in range(conf.gradient_scales):
            step = 2**scale
            rs, ms = r[..., ::step, ::step], mask[..., ::step, ::step]
            gx = (rs[..., :, 1:] - rs[..., :, :-1]).abs() * ms[..., :, 1:] * ms[..., :, :-1]
            gy = (rs[..., 1:, :] - rs[..., :-1, :]).abs() * ms[..., 1:, :] * ms[..., :-1, :]
            grad = grad + (gx.sum() + gy.sum()) / ms.sum().clamp(min=1)
        loss = loss + conf.gradient_weight * grad / conf.gradient_scales
    return loss


def _tensor_images(images: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(images.astype(np.float32) / 255.0)[:, None]


def predict_set(model: nn.Module, data: MonoSet, batch: int = 8) -> np.ndarray:
    """(N, S, S) relative inverse depth of a set's images."""
    model.eval()
    out = []
    with torch.inference_mode():
        for start in range(0, len(data), batch):
            out.append(model(_tensor_images(data.images[start : start + batch]))[:, 0].numpy())
    return np.concatenate(out)


def score_set(predicted: np.ndarray, data: MonoSet) -> dict:
    """AbsRel and the rest, 1-10 m and per band, pooled over the set's pixels, of each map
    fitted to its true range by least squares in inverse depth (1-10 m)."""
    fitted = [
        (scale_shift_invariant(p, t, MAIN_BAND_M), t)
        for p, t in zip(predicted, data.ranges, strict=True)
    ]
    pooled_p = np.concatenate([f.ravel() for f, _ in fitted])
    pooled_t = np.concatenate([t.ravel() for _, t in fitted])
    return {
        "main": depth_scores(pooled_p, pooled_t, MAIN_BAND_M),
        "bands": [{"band_m": list(b), **depth_scores(pooled_p, pooled_t, b)} for b in BANDS_M],
    }


@dataclass(frozen=True)
class MonoResult:
    """The exported model and how training went."""

    onnx: Path
    epochs: int
    best_epoch: int
    val_abs_rel: float
    seconds: float
    parameters: int
    history: list[dict]
    metadata: dict[str, str]


def train(
    conf: MonoConfig,
    train_set: MonoSet,
    val_set: MonoSet,
    out: Path,
    training_set: str = "",
    max_steps: int | None = None,
    start_from: nn.Module | None = None,
) -> MonoResult:
    """Train on `train_set`, stop early on `val_set`, export the best weights to `out`.
    `max_steps` (batches in all) cuts a run short: for smoke tests. `start_from` is a network
    to fine-tune (e.g. the shipped one, `training.adapt_mono.shipped_network`) instead of a
    new one."""
    for name, split in (("training", train_set), ("validation", val_set)):
        if len(split) == 0:
            raise ValueError(f"the {name} set is empty")
        if split.images.shape[1:] != (conf.input_size, conf.input_size):
            raise ValueError(
                f"the {name} set is {split.images.shape[1:]}, the network {conf.input_size}"
            )
    torch.manual_seed(conf.seed)
    torch.set_num_threads(conf.threads)
    model = start_from if start_from is not None else MonoDepthNet(conf.input_size, conf.widths)
    model = model.to(memory_format=torch.channels_last)
    optimiser = torch.optim.AdamW(model.parameters(), lr=conf.lr, weight_decay=conf.weight_decay)
    per_epoch = math.ceil(len(train_set) / conf.batch)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, conf.epochs * per_epoch)
    images = _tensor_images(train_set.images)
    targets = torch.from_numpy(train_set.inverse)[:, None]
    generator = torch.Generator().manual_seed(conf.seed)
    start = time.perf_counter()
    deadline = start + conf.hours * 3600
    best, best_epoch, best_state, epoch, steps = float("inf"), 0, None, 0, 0
    history: list[dict] = []
    for epoch in range(1, conf.epochs + 1):
        model.train()
        losses = []
        for index in torch.randperm(len(images), generator=generator).split(conf.batch):
            x, y = images[index], targets[index]
            flip = torch.rand(len(index), generator=generator) < 0.5
            x = torch.where(flip[:, None, None, None], x.flip(-1), x)
            y = torch.where(flip[:, None, None, None], y.flip(-1), y)
            optimiser.zero_grad()
            loss = ssi_loss(model(x.contiguous(memory_format=torch.channels_last)), y, conf)
            loss.backward()
            optimiser.step()
            schedule.step()
            losses.append(loss.item())
            steps += 1
            if time.perf_counter() > deadline or (max_steps and steps >= max_steps):
                break
        scores = score_set(predict_set(model, val_set), val_set)["main"]
        history.append(
            {
                "epoch": epoch,
                "train_loss": float(np.mean(losses)),
                "val_abs_rel": scores["abs_rel"],
                "seconds": round(time.perf_counter() - start, 1),
            }
        )
        print(json.dumps(history[-1]), flush=True)
        if scores["abs_rel"] < best or best_state is None:  # NaN: no pixel within 1-10 m
            best, best_epoch = scores["abs_rel"], epoch
            best_state = {k: v.clone() for k, v in model.state_dict().items()}
        elif epoch - best_epoch >= conf.patience:
            break
        if time.perf_counter() > deadline or (max_steps and steps >= max_steps):
            break
    seconds = time.perf_counter() - start
    model.load_state_dict(best_state)
    model = model.to(memory_format=torch.contiguous_format).eval()
    metadata = {
        "rover_vision.model": MODEL_KIND,
        "input_size": str(conf.input_size),
        "input": (
            "image (batch, 1, S, S) float32: the grey CLAHE-enhanced NavCam image scaled to "
            "[0, 1] by its dtype's maximum, resized to S x S with INTER_AREA by the runner"
        ),
        "output": (
            "inverse_depth (batch, 1, S, S) float32: relative inverse depth, larger = nearer, "
            "known up to a scale and shift"
        ),
        "training_set": training_set,
        "train_images": str(len(train_set)),
        "epochs": str(epoch),
        "best_epoch": str(best_epoch),
        "val_abs_rel": f"{best:.4f}",
        "config": json.dumps(asdict(conf), sort_keys=True),
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    example = torch.zeros(1, 1, conf.input_size, conf.input_size)
    export_onnx(model, example, out, ("image", "inverse_depth"), "batch", metadata)
    return MonoResult(
        out, epoch, best_epoch, best, seconds, parameter_count(model), history, metadata
    )


def load_sets(
    root: Path, drops: dict[str, tuple[list[int], int]], size: int, frames: int
) -> tuple[dict[str, MonoSet], dict[int, float]]:
    """Render the drops that are missing ({split: (seeds, sites)}), then read each split."""
    sets, seconds = {}, {}
    for name, (seeds, sites) in drops.items():
        parts = []
        for seed in seeds:
            folder, seconds[seed] = render_drop(root, seed, sites, frames)
            parts.append(drop_examples(folder, size))
        sets[name] = MonoSet.concat(parts)
    return sets, seconds


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(
        prog="python -m roverpipeline.training.train_mono", description=__doc__
    )
    parser.add_argument("--out", type=Path, required=True, help="the ONNX file to write")
    parser.add_argument("--train-seeds", type=int, nargs="+", default=[101, 102, 103, 104])
    parser.add_argument("--val-seed", type=int, default=105)
    parser.add_argument("--test-seed", type=int, default=106)
    parser.add_argument("--train-sites", type=int, default=16, help="sites per training drop")
    parser.add_argument(
        "--held-out-sites", type=int, default=4, help="sites per validation and test drop"
    )
    parser.add_argument("--frames", type=int, default=4, help="pairs per site")
    parser.add_argument(
        "--drops",
        type=Path,
        default=Path(tempfile.gettempdir()) / "rover-vision-mono-drops",
        help="where the drops are rendered (seed<N>-<sites>x<frames>/, reused when there)",
    )
    parser.add_argument("--hours", type=float, default=MonoConfig.hours)
    parser.add_argument("--epochs", type=int, default=MonoConfig.epochs)
    parser.add_argument("--input-size", type=int, default=MonoConfig.input_size)
    parser.add_argument("--report", type=Path, help="write the training report (JSON) here")
    args = parser.parse_args(argv)
    conf = MonoConfig(input_size=args.input_size, epochs=args.epochs, hours=args.hours)
    drops = {
        "train": (args.train_seeds, args.train_sites),
        "val": ([args.val_seed], args.held_out_sites),
        "test": ([args.test_seed], args.held_out_sites),
    }
    start = time.perf_counter()
    sets, rendered = load_sets(args.drops, drops, conf.input_size, args.frames)
    read_s = time.perf_counter() - start
    description = describe(drops, sets, args.frames)
    print(description, flush=True)
    result = train(conf, sets["train"], sets["val"], args.out, description)
    from rovervision.onnx_session import file_sha256

    test = score_set(predict_set_onnx(args.out, sets["test"]), sets["test"])
    report = {
        "onnx_sha256": file_sha256(args.out),
        "bytes": args.out.stat().st_size,
        "parameters": result.parameters,
        "render_seconds": {str(k): round(v, 1) for k, v in rendered.items()},
        "data_seconds": round(read_s, 1),
        "images": {name: len(s) for name, s in sets.items()},
        "training_seconds": round(result.seconds, 1),
        "epochs": result.epochs,
        "best_epoch": result.best_epoch,
        "val_abs_rel": result.val_abs_rel,
        "test": test,
        "history": result.history,
        "config": asdict(conf),
    }
    text = json.dumps(report, indent=2, default=float)
    if args.report:
        args.report.write_text(text + "\n")
    print(text)
    return report


def predict_set_onnx(path: Path, data: MonoSet) -> np.ndarray:
    """A set's maps by the exported file (what ships), through rovervision's runner."""
    from rovervision.depth.mono_net import MonoNet

    net = MonoNet(path, threads=2)
    return np.stack([net.predict(image) for image in data.images])


if __name__ == "__main__":
    main()
