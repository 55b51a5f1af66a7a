"""Does a camera model belong to an image? Catch models for another pixel grid."""

from __future__ import annotations

from rovervision.camera.models import CameraModel

# A principal point further than this many image sizes outside the image means the
# model is for another grid (full frame, other scale). Subframe tiles legitimately
# have theirs near or just past an edge: the Mars 2020 sol-731 tile has vc = 974 of 968.
PRINCIPAL_POINT_MARGIN = 0.5


def image_size_mismatch(
    model: CameraModel, size: tuple[int, int], *, margin: float = PRINCIPAL_POINT_MARGIN
) -> str | None:
    """Why `model` cannot be the model of an image of `size` (width, height), or None if it can."""
    width, height = size
    if model.image_size is not None and tuple(model.image_size) != (width, height):
        return f"the model is for {model.image_size[0]}x{model.image_size[1]} images, not {width}x{height}"
    hc, vc = model.hc, model.vc
    if not (
        -margin * width <= hc <= (1 + margin) * width
        and -margin * height <= vc <= (1 + margin) * height
    ):
        return (
            f"principal point ({hc:.1f}, {vc:.1f}) lies far outside the {width}x{height} image: "
            "the model is for another pixel grid (full frame or another scale)"
        )
    return None
