"""Synthetic camera rigs with known geometry, shared by the camera tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rovervision.camera import CAHV, CAHVOR, CAHVORE, read_model

DATA = Path(__file__).resolve().parent / "data" / "realdata"
SHARED_REALDATA = Path(__file__).resolve().parents[2] / "shared" / "realdata"
ISRO = DATA
M2020_PNGS = SHARED_REALDATA / "marsraw_m2020_navcam"

SIZE = (1024, 768)


def rotation(yaw_deg: float, pitch_deg: float, roll_deg: float) -> np.ndarray:
    """A camera-from-world rotation: world x forward, y left, z up; camera x right, y down, z forward."""
    base = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    y, p, r = np.radians([yaw_deg, pitch_deg, roll_deg])
    rz = np.array([[np.cos(y), -np.sin(y), 0], [np.sin(y), np.cos(y), 0], [0, 0, 1]])
    ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
    rx = np.array([[1, 0, 0], [0, np.cos(r), -np.sin(r)], [0, np.sin(r), np.cos(r)]])
    return base @ (rz @ ry @ rx).T


def pinhole(center, yaw=0.0, pitch=10.0, roll=0.0, f=(1400.0, 1402.0), pp=(511.0, 383.0), skew=0.0):
    k = np.array([[f[0], skew, pp[0]], [0, f[1], pp[1]], [0, 0, 1]])
    r = rotation(yaw, pitch, roll)
    return CAHV.from_krt(k, r, -r @ np.asarray(center, float), image_size=SIZE)


def stereo_cahv() -> tuple[CAHV, CAHV]:
    """A NavCam-like pair: 0.24 m baseline, slight toe-in, 10 degrees down, 1.5 degrees of roll."""
    left = pinhole([0.0, 0.12, 1.0], yaw=1.0, pitch=10.0, roll=1.5, skew=0.8)
    right = pinhole(
        [0.01, -0.12, 1.0], yaw=-1.0, pitch=10.5, roll=1.4, f=(1398.0, 1401.0), pp=(515.0, 380.0)
    )
    return left, right


def with_distortion(model: CAHV, kind: str, model_type: int = 1, linearity: float = 1.0):
    """The same linear part with radial distortion (CAHVOR) and a moving pupil (CAHVORE)."""
    axis = model.a / np.linalg.norm(model.a)
    o = axis + np.array([0.004, -0.003, 0.002])
    o /= np.linalg.norm(o)
    if kind == "CAHVOR":
        return CAHVOR(
            c=model.c, a=model.a, h=model.h, v=model.v, o=o, r=[0.0, -0.12, 0.03], image_size=SIZE
        )
    return CAHVORE(
        c=model.c,
        a=model.a,
        h=model.h,
        v=model.v,
        o=o,
        r=[0.0, -0.05, 0.01],
        e=[0.002, 0.004, -0.001],
        model_type=model_type,
        linearity=linearity,
        image_size=SIZE,
    )


def distorted_models() -> dict[str, object]:
    left, _ = stereo_cahv()
    return {
        "CAHVOR": with_distortion(left, "CAHVOR"),
        "CAHVORE1": with_distortion(left, "CAHVORE", 1, 1.0),
        "CAHVORE2": with_distortion(left, "CAHVORE", 2, 0.0),
        "CAHVORE3": with_distortion(left, "CAHVORE", 3, 0.37),
        "CAHVORE3-negative": with_distortion(left, "CAHVORE", 3, -0.25),
    }


def isro_rig():
    return read_model(ISRO / "ch3_nav_left_cahv.txt", units="mm"), read_model(
        ISRO / "ch3_nav_right_cahv.txt", units="mm"
    )


def pixel_grid(size, step=4) -> np.ndarray:
    """Every step-th pixel of an image, its last row and column included."""
    w, h = size
    xs = np.unique(np.append(np.arange(0, w, step), w - 1)).astype(float)
    ys = np.unique(np.append(np.arange(0, h, step), h - 1)).astype(float)
    gx, gy = np.meshgrid(xs, ys)
    return np.stack([gx.ravel(), gy.ravel()], axis=1)
