"""Training the distance network (stage 7) on a training-set artifact, exported to ONNX.

Two variants, trained and scored the same way (MAE, NAdam, early stopping with patience 10
on the validation split, inputs and outputs normalised on the training split):

- `paper`: the paper's network, (x1, y1, x2, y2) -> 128 -> 64 -> 16 -> 3, LeakyReLU. Its
  output (`AnnConfig.output`) is, by default, `inverse-depth`: about the left camera centre,
  the inverse of the forward coordinate and the ray's two slopes (1/X, Y/X, Z/X), turned into
  metres inside the graph. Stereo resolves inverse depth about equally well at every range,
  so a loss there weighs each band by what the rig can tell (a loss on metres is all far
  points), and the map from the pixels to it is nearly a quadratic, so a linear map of the
  pixels' quadratic features, started at its least-squares fit, carries it and the network
  learns the residual (its last layer starting at zero, NAdam 1e-4). `xyz` is the paper's
  own: metres out of the last layer, NAdam 1e-3.
- `physics`: the same inputs through the rig's analytic CAHV triangulation (two rays, their
  closest approach) as a prior, plus a small learned residual (4 -> 64 -> 16 -> 3, its last
  layer starting at zero), so the network starts from the geometry and learns only what
  the geometry misses. It needs a CAHV rig (the Pragyan NavCams are).

The normalisation (and the prior) are inside the exported graph: the ONNX model maps raw
pixel coordinates to metres. Its metadata carries the variant, the rig id and the range
of distances it was trained on, so inference can flag what lies beyond it.
Torch is needed here only (the [train] extra); inference reads the ONNX file.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from datetime import date
from pathlib import Path

import numpy as np
import torch
from torch import nn

from roverpipeline.training.ann_data import Split, TrainingData
from roverpipeline.training.onnx_export import export_onnx
from rovervision.camera import CAHV, StereoRig
from rovervision.onnx_session import file_sha256

VARIANTS = ("paper", "physics")
OUTPUTS = ("xyz", "inverse-depth")
_DEFAULT_OUTPUT = {"paper": "inverse-depth", "physics": "xyz"}
_MIN_INVERSE_DEPTH = 1e-3  # 1 km: a prediction past the horizon stays finite and is flagged


@dataclass(frozen=True)
class AnnConfig:
    """The network's training (the paper's settings)."""

    variant: str = "paper"
    lr: float | None = None  # None: 1e-3, the paper's; 1e-4 where training starts from a fit
    batch: int = 256
    max_epochs: int = 400
    patience: int = 10
    seed: int = 0
    threads: int = 1
    output: str | None = None  # what the last layer gives (OUTPUTS; None: the variant's own)

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(f"unknown variant {self.variant!r} (known: {', '.join(VARIANTS)})")
        if self.output is None:
            object.__setattr__(self, "output", _DEFAULT_OUTPUT[self.variant])
        if self.lr is None:
            object.__setattr__(self, "lr", 1e-4 if self.output == "inverse-depth" else 1e-3)
        if self.output not in OUTPUTS:
            raise ValueError(f"unknown output {self.output!r} (known: {', '.join(OUTPUTS)})")
        if self.output != "xyz" and self.variant != "paper":
            raise ValueError(f"output {self.output!r} is the paper network's only")


def _mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for k in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[k], sizes[k + 1]))
        if k < len(sizes) - 2:
            layers.append(nn.LeakyReLU())
    return nn.Sequential(*layers)


class _Normalised(nn.Module):
    """Raw pixels in, metres out: the normalisation of the training split inside the graph
    (`targets`: what the last layer gives, the labels themselves unless said)."""

    def __init__(self, train: Split, targets: np.ndarray | None = None) -> None:
        super().__init__()
        outputs = train.xyz if targets is None else targets
        for name, values in (("in", train.pixels), ("out", outputs)):
            self.register_buffer(
                f"{name}_mean", torch.tensor(values.mean(axis=0), dtype=torch.float32)
            )
            self.register_buffer(
                f"{name}_std", torch.tensor(values.std(axis=0) + 1e-9, dtype=torch.float32)
            )

    def scaled(self, pixels: torch.Tensor) -> torch.Tensor:
        return (pixels - self.in_mean) / self.in_std


class PaperNetwork(_Normalised):
    """The paper's 4-128-64-16-3 LeakyReLU network."""

    def __init__(self, train: Split) -> None:
        super().__init__(train)
        self.body = _mlp([4, 128, 64, 16, 3])

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        return self.body(self.scaled(pixels)) * self.out_std + self.out_mean


def inverse_depth(xyz: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """(1/X, Y/X, Z/X) of points about `origin`, X the rig's forward axis: what the
    inverse-depth paper network learns. Refused for a point not ahead of `origin`."""
    rel = np.asarray(xyz, float) - origin
    if not np.all(rel[:, 0] > 0):
        raise ValueError("the inverse-depth output needs every point ahead of the left camera")
    return np.column_stack([1.0 / rel[:, 0], rel[:, 1] / rel[:, 0], rel[:, 2] / rel[:, 0]])


def _quadratic(scaled: torch.Tensor) -> torch.Tensor:
    """The normalised pixels and their pairwise products: two CAHV rays' inverse depth and
    slopes are ratios of low-order polynomials of the pixels, which a quadratic nearly is."""
    products = [scaled[:, i : i + 1] * scaled[:, j : j + 1] for i in range(4) for j in range(i, 4)]
    return torch.cat([scaled, *products], dim=1)


class InverseDepthNetwork(_Normalised):
    """(1/X, Y/X, Z/X) about the left camera centre, turned into metres in the graph: a linear
    map of the pixels' quadratic features, started at its least-squares fit to the training
    split, plus the paper's 4-128-64-16-3 network as a residual starting at zero. Trained on
    its normalised output (`encoded`)."""

    def __init__(self, train: Split, origin: np.ndarray) -> None:
        super().__init__(train, inverse_depth(train.xyz, origin))
        self.register_buffer("origin", torch.tensor(origin, dtype=torch.float32))
        self.geometry = nn.Linear(14, 3)
        self.body = _mlp([4, 128, 64, 16, 3])
        nn.init.zeros_(self.body[-1].weight)
        nn.init.zeros_(self.body[-1].bias)
        with torch.no_grad():
            features = _quadratic(self.scaled(torch.tensor(train.pixels, dtype=torch.float32)))
            design = torch.cat([features.double(), torch.ones(len(features), 1).double()], 1)
            coef = torch.linalg.lstsq(design, self.encode(train.xyz).double()).solution
            self.geometry.weight.copy_(coef[:-1].T.float())
            self.geometry.bias.copy_(coef[-1].float())

    def encoded(self, pixels: torch.Tensor) -> torch.Tensor:
        scaled = self.scaled(pixels)
        return self.geometry(_quadratic(scaled)) + self.body(scaled)

    def encode(self, xyz: np.ndarray) -> torch.Tensor:
        """The training target of points `xyz`: their normalised inverse depth and slopes."""
        origin = self.origin.double().numpy()
        z = (inverse_depth(xyz, origin) - self.out_mean.double().numpy()) / self.out_std.numpy()
        return torch.tensor(z, dtype=torch.float32)

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        z = self.encoded(pixels) * self.out_std + self.out_mean
        inverse = torch.clamp(z[:, :1], min=_MIN_INVERSE_DEPTH)
        ray = torch.cat([torch.ones_like(inverse), z[:, 1:]], dim=1)
        return self.origin + ray / inverse


class PhysicsNetwork(_Normalised):
    """CAHV closest-approach triangulation of the two pixel rays, plus a learned residual."""

    def __init__(self, train: Split, rig: StereoRig) -> None:
        super().__init__(train)
        if not (isinstance(rig.left, CAHV) and isinstance(rig.right, CAHV)):
            raise TypeError("the physics-informed network needs a CAHV rig (no distortion terms)")
        for side, model in (("l", rig.left), ("r", rig.right)):
            for name in ("c", "a", "h", "v"):
                vector = getattr(model, name)
                self.register_buffer(f"{side}_{name}", torch.tensor(vector, dtype=torch.float64))
        self.residual = _mlp([4, 64, 16, 3])
        nn.init.zeros_(self.residual[-1].weight)
        nn.init.zeros_(self.residual[-1].bias)

    def _ray(self, side: str, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        a, h, v = (getattr(self, f"{side}_{n}") for n in ("a", "h", "v"))
        d = torch.linalg.cross(v - y[:, None] * a, h - x[:, None] * a)
        d = d / torch.linalg.norm(d, dim=1, keepdim=True)
        return d * torch.sign((d * a).sum(dim=1, keepdim=True))

    def prior(self, pixels: torch.Tensor) -> torch.Tensor:
        p = pixels.double()
        u1, u2 = self._ray("l", p[:, 0], p[:, 1]), self._ray("r", p[:, 2], p[:, 3])
        w = self.l_c - self.r_c
        b = (u1 * u2).sum(dim=1)
        d, e = (u1 * w).sum(dim=1), (u2 * w).sum(dim=1)
        denom = 1.0 - b * b
        s, t = (b * e - d) / denom, (e - b * d) / denom
        return (0.5 * (self.l_c + s[:, None] * u1 + self.r_c + t[:, None] * u2)).float()

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        return self.prior(pixels) + self.residual(self.scaled(pixels)) * self.out_std


def _mae(model: nn.Module, split: Split) -> float:
    with torch.no_grad():
        predicted = model(torch.tensor(split.pixels, dtype=torch.float32)).numpy()
    return float(np.mean(np.abs(predicted - split.xyz)))


def _encoded_mae(model: InverseDepthNetwork, split: Split) -> float:
    """The inverse-depth network's loss on `split`: what it stops early on, as it trains on it
    (the metres' MAE is all far points)."""
    with torch.no_grad():
        predicted = model.encoded(torch.tensor(split.pixels, dtype=torch.float32))
        return float(torch.mean(torch.abs(predicted - model.encode(split.xyz))))


def _copied(model: nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in model.state_dict().items()}


@dataclass(frozen=True)
class AnnResult:
    """The exported model and how training went."""

    onnx: Path
    epochs: int
    best_epoch: int
    val_mae_m: float
    metadata: dict[str, str]


def train_ann(
    conf: AnnConfig, train: Split, val: Split, rig: StereoRig, rig_id: str, out: Path
) -> AnnResult:
    """Train one variant on `train`, stop early on `val`, export the best weights to `out`."""
    for name, split in (("training", train), ("validation", val)):
        if len(split.xyz) == 0:
            raise ValueError(f"the {name} split is empty: label more pairs")
    torch.manual_seed(conf.seed)
    torch.set_num_threads(conf.threads)
    model: nn.Module
    if conf.output == "inverse-depth":
        model = InverseDepthNetwork(train, rig.left.center)
        target, forward, score_of = model.encode(train.xyz), model.encoded, _encoded_mae
    else:
        model = PaperNetwork(train) if conf.variant == "paper" else PhysicsNetwork(train, rig)
        target, forward, score_of = torch.tensor(train.xyz, dtype=torch.float32), model, _mae
    optimiser = torch.optim.NAdam(model.parameters(), lr=conf.lr)
    loss_fn = nn.L1Loss()
    pixels = torch.tensor(train.pixels, dtype=torch.float32)
    generator = torch.Generator().manual_seed(conf.seed)
    best, best_epoch, best_state, epoch = float("inf"), 0, None, 0
    if conf.output == "inverse-depth":  # its start is a fit already: training may only beat it
        best, best_state = score_of(model, val), _copied(model)
    for epoch in range(1, conf.max_epochs + 1):
        model.train()
        for index in torch.randperm(len(pixels), generator=generator).split(conf.batch):
            optimiser.zero_grad()
            loss = loss_fn(forward(pixels[index]), target[index])
            loss.backward()
            optimiser.step()
        model.eval()
        score = score_of(model, val)
        if score < best:
            best, best_epoch = score, epoch
            best_state = _copied(model)
        elif epoch - best_epoch >= conf.patience:
            break
    model.load_state_dict(best_state)
    model.eval()
    val_mae = _mae(model, val)  # metres, whatever it stopped on
    ranges = np.linalg.norm(train.xyz - rig.left.center, axis=1)
    metadata = {
        "rover_vision.model": "distance-network",
        "variant": conf.variant,
        "rig_id": rig_id,
        "range_min_m": f"{ranges.min():.4f}",
        "range_max_m": f"{ranges.max():.4f}",
        "train_points": str(len(train.xyz)),
        "config": json.dumps(asdict(conf), sort_keys=True),
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    export_onnx(model, torch.zeros(2, 4), out, ("pixels", "xyz"), "points", metadata)
    return AnnResult(out, epoch, best_epoch, val_mae, metadata)


def card(variant: str, result: AnnResult, scores: dict, data: TrainingData, source: str) -> str:
    """The model card of a trained distance network (markdown, on the cards' template)."""
    counts = {name: len(s.xyz) for name, s in data.splits.items()}
    meta = result.metadata
    conf = json.loads(meta["config"])

    def row(name: str, s: dict) -> str:
        low, high = s["iqr_cm"]
        return f"| {name} | {s['median_cm']:.4f} cm | {low:.4f}-{high:.4f} cm | {s['n']} |"

    return f"""# distance-{variant}

{_WHAT[variant]}: a keypoint's pixels in the left and right images to its point in metres in
the rig frame, for the rig {data.rig_id}.

## File
- `{result.onnx.name}`, sha256 `{file_sha256(result.onnx)}`, {result.onnx.stat().st_size} bytes,
  made {date.today().isoformat()}.
- Input `pixels`, float32 (points, 4): x1, y1, x2, y2, JPL pixels of the left and right images.
  Output `xyz`, float32 (points, 3): metres in the rig frame.
- Metadata: variant {variant}, rig_id {data.rig_id}, trained distances
  {meta["range_min_m"]}-{meta["range_max_m"]} m (points beyond them are flagged, not capped).

## Data
{source}: keypoints train {counts["train"]}, val {counts["val"]}, test {counts["test"]}, split by
scene (no scene in two splits), labelled by CAHV least squares on each pair's own camera models.

## Training
`rover-vision train-ann --variant {variant}`: MAE on the {conf["output"]} output,
NAdam {conf["lr"]:g}, early stopping with patience 10: {result.epochs} epochs (best
{result.best_epoch}), validation MAE {result.val_mae_m * 100:.4f} cm.

## Scores
| test split, 1-10 m | median | IQR | points |
|---|---|---|---|
{row("network vs CAHV labels", scores["vs_cahv"])}
{row("network vs truth", scores["vs_truth"])}
{row("CAHV vs truth", scores["cahv_vs_truth"])}

## Limits
Trained on CAHV labels, it is at best as accurate as CAHV; it serves only the rig whose id it
carries.

## Licence
Apache-2.0, as rover-vision.
"""


_WHAT = {
    "paper": (
        "The paper's distance network (4 -> 128 -> 64 -> 16 -> 3, LeakyReLU; with the "
        "inverse-depth output, a residual on a linear map of the pixels' quadratic features)"
    ),
    "physics": (
        "The physics-informed distance network (the rig's CAHV triangulation inside the graph "
        "plus a learned 4 -> 64 -> 16 -> 3 residual)"
    ),
}
