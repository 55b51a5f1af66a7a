"""A tiny randomly initialised Depth Anything V2 model in the Hugging Face layout, for tests
(no weights can be downloaded here)."""

from __future__ import annotations

from pathlib import Path

MAX_DEPTH = 80  # DepthAnythingConfig wants an int


def save_tiny_model(folder: Path, metric: bool, seed: int = 0) -> Path:
    """A randomly initialised 2-layer DINOv2 + DPT model in the Hugging Face layout."""
    import torch
    import transformers

    backbone = transformers.Dinov2Config(
        hidden_size=32,
        num_hidden_layers=2,
        num_attention_heads=2,
        intermediate_size=64,
        patch_size=14,
        image_size=56,
        out_indices=[1, 2],
        reshape_hidden_states=False,
    )
    config = transformers.DepthAnythingConfig(
        backbone_config=backbone,
        reassemble_hidden_size=32,
        reassemble_factors=[2, 0.5],
        neck_hidden_sizes=[8, 16],
        fusion_hidden_size=16,
        head_hidden_size=8,
        depth_estimation_type="metric" if metric else "relative",
        max_depth=MAX_DEPTH if metric else 1,
    )
    torch.manual_seed(seed)
    model = transformers.DepthAnythingForDepthEstimation(config)
    with torch.no_grad():  # the default init makes a constant map; spread the weights out
        for param in model.parameters():
            param.normal_(0.0, 0.2)
    model.save_pretrained(folder)
    return folder
