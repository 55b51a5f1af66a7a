"""mAP50 on the validation sets when one detector's weights run at other input sizes: whether a
class is limited by resolution (it gains at a larger input) or by what the network learned.

    python benchmarks/input_size.py --model A.onnx --synth DROP ... --coco VALID_SPLIT \
        [--size 640 --size 800 ...]

The exports are fully convolutional with dynamic height and width, and the Detector reads its
input size from the `imgsz` metadata, so each size runs a copy of the model with only that
entry changed. The synthetic drops are scored on their val sites; never give a test split here.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import onnx
from rich.console import Console
from rich.table import Table

from roverpipeline.training.eval_detector import coco_images, evaluate_model, synth_images

SIZES = (480, 640, 736, 800, 960)


def at_input_size(model: Path, size: int, folder: Path) -> Path:
    """A copy of `model` under `folder` whose metadata asks for a size x size input."""
    graph = onnx.load(str(model))
    entries = {prop.key: prop for prop in graph.metadata_props}
    if "imgsz" not in entries:
        raise ValueError(f"{model}: no 'imgsz' metadata (not a rover-vision detector export)")
    entries["imgsz"].value = f"[{size}, {size}]"
    path = folder / f"{model.stem}-at{size}.onnx"
    onnx.save(graph, str(path))
    return path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, required=True)
    parser.add_argument("--synth", type=Path, action="append", required=True)
    parser.add_argument("--coco", type=Path, required=True, help="a COCO validation split")
    parser.add_argument("--size", type=int, action="append", help="input sizes to try")
    args = parser.parse_args()
    synthetic = [i for drop in args.synth for i in synth_images(drop, "val")]
    real = coco_images(args.coco)
    table = Table(
        title=f"{args.model.name} by input size (synthetic val {len(synthetic)} images, "
        f"{args.coco.name} {len(real)} images)"
    )
    columns = ("input", "synthetic val", "its craters", args.coco.name, "its craters", "sum")
    for column in columns:
        table.add_column(column, justify="right")
    with tempfile.TemporaryDirectory() as scratch:
        for size in args.size or SIZES:
            model = at_input_size(args.model, size, Path(scratch))
            scores = [evaluate_model(model, images) for images in (synthetic, real)]
            cells = []
            for score in scores:
                cells += [f"{score['map50']:.3f}", f"{score['per_class']['crater']['map50']:.3f}"]
            table.add_row(str(size), *cells, f"{scores[0]['map50'] + scores[1]['map50']:.3f}")
    Console(width=120).print(table)


if __name__ == "__main__":
    main()
