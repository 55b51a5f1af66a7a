"""CAHV, CAHVOR and CAHVORE camera models (JPL), vectorized over points.

Conventions, as JPL's: pixel (0, 0) is the centre of the upper-left pixel, x is the
sample (column) and y the line (row). Lengths (C, E and every point) are in metres.
The models are kept exactly as written (A need not be a unit vector: the ISRO NavCam
models have |A| = 1.014); the computations use the equivalent model with A, H and V
divided together by |A|, which projects every point to the same pixel.
"""

from __future__ import annotations

import abc
import dataclasses
import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

_NEWTON_MAX_STEPS = 100
_NEWTON_TOLERANCE = 1e-12  # relative step; one more quadratic step lands at machine precision
_SMALL_ANGLE = 1e-8
_DIRECTIONS = ("a", "h", "v", "o")  # the vectors that rotate with the frame (R and E do not)


class CameraModelError(ValueError):
    """A camera model that cannot be used: degenerate, non-finite or inconsistent."""


def _vector(name: str, value: object) -> np.ndarray:
    arr = np.array(value, dtype=np.float64).reshape(-1)
    if arr.shape != (3,):
        raise CameraModelError(f"{name} must have 3 components, got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise CameraModelError(f"{name} is not finite: {arr.tolist()}")
    arr.setflags(write=False)
    return arr


def _unit(name: str, vec: np.ndarray) -> np.ndarray:
    norm = float(np.linalg.norm(vec))
    if norm < 1e-12:
        raise CameraModelError(f"{name} is a zero vector")
    return vec / norm


def _rows_dot(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", x, y)


def _normalize_rows(x: np.ndarray) -> np.ndarray:
    """x scaled to unit rows, in place."""
    x /= np.sqrt(_rows_dot(x, x))[:, None]
    return x


def _as_rows(values: object, width: int, what: str) -> tuple[np.ndarray, tuple[int, ...]]:
    arr = np.asarray(values, dtype=np.float64)
    if arr.ndim == 0 or arr.shape[-1] != width:
        raise ValueError(f"{what} must have shape (..., {width}), got {arr.shape}")
    return arr.reshape(-1, width), arr.shape[:-1]


def _image_size(value: object) -> tuple[int, int] | None:
    if value is None:
        return None
    width, height = (int(v) for v in value)  # type: ignore[union-attr]
    if width <= 0 or height <= 0:
        raise CameraModelError(f"image_size must be positive, got {width}x{height}")
    return width, height


class _CameraBase(abc.ABC):
    """The linear (CAHV) part shared by every model of the family."""

    _VECTORS: ClassVar[tuple[str, ...]] = ("c", "a", "h", "v")
    c: np.ndarray
    a: np.ndarray
    h: np.ndarray
    v: np.ndarray
    image_size: tuple[int, int] | None

    def _validate(self) -> None:
        for name in self._VECTORS:
            object.__setattr__(self, name, _vector(name.upper(), getattr(self, name)))
        object.__setattr__(self, "image_size", _image_size(self.image_size))
        a_norm = float(np.linalg.norm(self.a))
        a_unit = _unit("A", self.a)
        h_unit = self.h / a_norm
        v_unit = self.v / a_norm
        for name, vec in (("H", h_unit), ("V", v_unit)):
            norm = float(np.linalg.norm(vec))
            if norm == 0.0:
                raise CameraModelError(f"{name} is a zero vector")
            if np.linalg.norm(np.cross(a_unit, vec)) < 1e-9 * norm:
                raise CameraModelError(f"A is parallel to {name}: the model is degenerate")
        hs = float(np.linalg.norm(np.cross(a_unit, h_unit)))
        vs = float(np.linalg.norm(np.cross(a_unit, v_unit)))
        h_axis = (h_unit - (a_unit @ h_unit) * a_unit) / hs
        v_axis = (v_unit - (a_unit @ v_unit) * a_unit) / vs
        if np.linalg.norm(np.cross(h_axis, v_axis)) < 1e-6:
            raise CameraModelError("H and V give parallel image axes: the model is degenerate")
        object.__setattr__(self, "_a_unit", a_unit)
        object.__setattr__(self, "_hva", np.stack([h_unit, v_unit, a_unit], axis=1))
        # The ray of pixel (x, y) is (V - yA) x (H - xA) = VxH + x AxV + y HxA.
        v_cross_h = np.cross(v_unit, h_unit)
        sign = 1.0 if v_cross_h @ a_unit > 0 else -1.0
        object.__setattr__(self, "_ray_base", sign * v_cross_h)
        object.__setattr__(
            self,
            "_ray_gradient",
            sign * np.stack([np.cross(a_unit, v_unit), np.cross(h_unit, a_unit)]),
        )
        object.__setattr__(self, "_ray_scale", float(v_cross_h @ a_unit))

    # --- internal ("photogrammetric") quantities, as JPL's cmod_cahv_internal ---
    @property
    def center(self) -> np.ndarray:
        """The camera centre C (for CAHVORE: the entrance pupil of the axial ray)."""
        return self.c

    @property
    def hc(self) -> float:
        """Horizontal image coordinate of the principal point, pixels."""
        return float(self._hva[:, 0] @ self._a_unit)

    @property
    def vc(self) -> float:
        """Vertical image coordinate of the principal point, pixels."""
        return float(self._hva[:, 1] @ self._a_unit)

    @property
    def hs(self) -> float:
        """Horizontal focal length, pixels."""
        return float(np.linalg.norm(np.cross(self._a_unit, self._hva[:, 0])))

    @property
    def vs(self) -> float:
        """Vertical focal length, pixels."""
        return float(np.linalg.norm(np.cross(self._a_unit, self._hva[:, 1])))

    @property
    def h_prime(self) -> np.ndarray:
        """Unit image-plane x axis H' = (H - hc A) / hs."""
        return (self._hva[:, 0] - self.hc * self._a_unit) / self.hs

    @property
    def v_prime(self) -> np.ndarray:
        """Unit image-plane y axis V' = (V - vc A) / vs."""
        return (self._hva[:, 1] - self.vc * self._a_unit) / self.vs

    @property
    def theta(self) -> float:
        """Angle between the image axes, radians (-pi/2 for a normal camera)."""
        h, v, a = self._hva.T
        return math.atan2(float(np.cross(v, h) @ a), float(np.cross(a, v) @ np.cross(a, h)))

    @property
    def unit_axis(self) -> np.ndarray:
        """A / |A|: the direction the camera looks along."""
        return self._a_unit

    # --- the linear part of the projection ---
    def _linear_project(self, p: np.ndarray) -> np.ndarray:
        # three dot products a row, not one (N, 3) x (3, 3) product: OpenBLAS splits that
        # product across its threads, which on busy cores costs several times the work
        h, v, w = (np.einsum("ij,j->i", p, axis) for axis in self._hva.T)
        with np.errstate(divide="ignore", invalid="ignore"):
            pixels = np.stack([h / w, v / w], axis=1)
        pixels[~(w > 0)] = np.nan
        return pixels

    def _linear_rays(self, px: np.ndarray) -> np.ndarray:
        """Unnormalized ray (V - yA) x (H - xA), signed to point into the scene."""
        rays = px @ self._ray_gradient
        rays += self._ray_base
        return rays

    def project(self, points: object) -> np.ndarray:
        """Pixels (..., 2) of points (..., 3); NaN where a point cannot be imaged."""
        p, shape = _as_rows(points, 3, "points")
        return self._project_rows(p - self.c).reshape(*shape, 2)

    def unproject(self, pixels: object) -> tuple[np.ndarray, np.ndarray]:
        """Rays (origins, unit directions into the scene), each (..., 3), of pixels (..., 2)."""
        px, shape = _as_rows(pixels, 2, "pixels")
        origins, directions = self._unproject_rows(px)
        origins = np.broadcast_to(origins, directions.shape).copy()
        return origins.reshape(*shape, 3), directions.reshape(*shape, 3)

    @abc.abstractmethod
    def _project_rows(self, p: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) of points p (N, 3) given relative to C."""

    @abc.abstractmethod
    def _unproject_rows(self, px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ray origins ((N, 3), or C alone for a central model) and unit directions (N, 3)."""

    # --- model arithmetic ---
    def scaled(
        self,
        factor: float | tuple[float, float],
        *,
        image_size: tuple[int, int] | None = None,
        half_pixel: bool = True,
    ):
        """The model of this camera's image resampled by `factor` (0.25: 4x downsampled;
        a (horizontal, vertical) pair to change the aspect).

        With half_pixel (the default) pixel centres map as x' = factor (x + 0.5) - 0.5,
        which is what area-averaging and cv2.resize do; without it x' = factor x, as
        JPL's cmod_cahv_scale does.
        """
        fx, fy = (factor, factor) if np.isscalar(factor) else factor
        if not (fx > 0 and fy > 0):
            raise CameraModelError(f"scale factor must be positive, got {factor}")
        offset_x = (fx - 1.0) / 2.0 if half_pixel else 0.0
        offset_y = (fy - 1.0) / 2.0 if half_pixel else 0.0
        if image_size is None and self.image_size is not None:
            image_size = (round(self.image_size[0] * fx), round(self.image_size[1] * fy))
        return dataclasses.replace(
            self,
            h=fx * self.h + offset_x * self.a,
            v=fy * self.v + offset_y * self.a,
            image_size=image_size,
        )

    def shifted(self, x0: float, y0: float, *, image_size: tuple[int, int] | None = None):
        """The model of a subframe whose first pixel is pixel (x0, y0) (0-based) of this one."""
        return dataclasses.replace(
            self, h=self.h - x0 * self.a, v=self.v - y0 * self.a, image_size=image_size
        )

    def moved(self, rotation: object, translation: object):
        """The same camera expressed in another frame, where P' = rotation @ P + translation."""
        rot = np.asarray(rotation, dtype=np.float64)
        if rot.shape != (3, 3) or not np.allclose(rot @ rot.T, np.eye(3), atol=1e-9):
            raise CameraModelError("rotation must be a 3x3 orthonormal matrix")
        if np.linalg.det(rot) < 0:
            raise CameraModelError("rotation must not be a reflection (det = -1)")
        changes = {name: rot @ getattr(self, name) for name in _DIRECTIONS if name in self._VECTORS}
        changes["c"] = rot @ self.c + _vector("translation", translation)
        return dataclasses.replace(self, **changes)

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return all(
            np.array_equal(getattr(self, f.name), getattr(other, f.name))
            for f in dataclasses.fields(self)  # type: ignore[arg-type]
        )

    def __hash__(self) -> int:
        values = (getattr(self, f.name) for f in dataclasses.fields(self))  # type: ignore[arg-type]
        return hash(tuple(v.tobytes() if isinstance(v, np.ndarray) else v for v in values))


@dataclass(frozen=True, eq=False, kw_only=True)
class CAHV(_CameraBase):
    """Linear pinhole model (may have skew)."""

    c: np.ndarray
    a: np.ndarray
    h: np.ndarray
    v: np.ndarray
    image_size: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        self._validate()

    def _project_rows(self, p: np.ndarray) -> np.ndarray:
        return self._linear_project(p)

    def _unproject_rows(self, px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.c, _normalize_rows(self._linear_rays(px))

    def projection_matrix(self) -> np.ndarray:
        """The 3x4 matrix [M | -M C] with rows H, V, A of M (A unit)."""
        m = self._hva.T
        return np.hstack([m, (-m @ self.c)[:, None]])

    def krt(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(K, R, t) with pixel ~ K (R P + t): K upper triangular (skew kept), R a rotation.

        R's rows are the camera axes (x along H', y down, z along A), as OpenCV's.
        """
        h, _, a = self._hva.T
        y_axis = self.v_prime
        x_axis = np.cross(y_axis, a)
        k = np.array([[h @ x_axis, h @ y_axis, h @ a], [0.0, self.vs, self.vc], [0.0, 0.0, 1.0]])
        r = np.stack([x_axis, y_axis, a])
        return k, r, -r @ self.c

    @classmethod
    def from_projection_matrix(
        cls, matrix: object, *, image_size: tuple[int, int] | None = None
    ) -> CAHV:
        """The CAHV model of a 3x4 projection matrix given up to scale."""
        p = np.asarray(matrix, dtype=np.float64)
        if p.shape != (3, 4) or not np.all(np.isfinite(p)):
            raise CameraModelError(f"a projection matrix must be a finite 3x4 array, got {p.shape}")
        m = p[:, :3]
        scale = np.linalg.norm(m[2])
        if scale < 1e-12 or abs(np.linalg.det(m)) < 1e-12 * scale**3:
            raise CameraModelError("the projection matrix is singular")
        if np.linalg.det(m) < 0:  # a normal camera has det(M) > 0: points in front have w > 0
            scale = -scale
        m = m / scale
        return cls(
            c=-np.linalg.solve(m, p[:, 3] / scale), a=m[2], h=m[0], v=m[1], image_size=image_size
        )

    @classmethod
    def from_krt(
        cls, k: object, r: object, t: object, *, image_size: tuple[int, int] | None = None
    ) -> CAHV:
        """The CAHV model of pixel ~ K (R P + t)."""
        k_arr, r_arr = np.asarray(k, dtype=np.float64), np.asarray(r, dtype=np.float64)
        t_arr = np.asarray(t, dtype=np.float64).reshape(3, 1)
        return cls.from_projection_matrix(k_arr @ np.hstack([r_arr, t_arr]), image_size=image_size)


class _RadialBase(_CameraBase):
    """What CAHVOR and CAHVORE share: the optical axis O and radial terms R."""

    o: np.ndarray
    r: np.ndarray

    def _validate(self) -> None:
        super()._validate()
        o_unit = _unit("O", self.o)
        if o_unit @ self._a_unit <= 0:
            raise CameraModelError("O points away from A: the model is degenerate")
        object.__setattr__(self, "_o_unit", o_unit)


def _newton(f_and_slope, start: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vectorized Newton: the roots, and where each converged with a positive slope.

    f_and_slope(x, index) gives the residual and its slope at x for the elements
    `index`; only elements still moving are iterated.
    """
    x = start.copy()
    ok = np.isfinite(x)
    active = np.flatnonzero(ok)
    for _ in range(_NEWTON_MAX_STEPS):
        value, slope = f_and_slope(x[active], active)
        rising = slope > 0
        ok[active[~rising]] = False
        step = value[rising] / slope[rising]
        active = active[rising]
        x[active] -= step
        moving = np.abs(step) > _NEWTON_TOLERANCE * np.maximum(1.0, np.abs(x[active]))
        active = active[moving]
        if active.size == 0:
            break
    ok[active] = False
    return x, ok & np.isfinite(x)


@dataclass(frozen=True, eq=False, kw_only=True)
class CAHVOR(_RadialBase):
    """CAHV with radial distortion about the optical axis O."""

    _VECTORS: ClassVar[tuple[str, ...]] = ("c", "a", "h", "v", "o", "r")
    c: np.ndarray
    a: np.ndarray
    h: np.ndarray
    v: np.ndarray
    o: np.ndarray
    r: np.ndarray
    image_size: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        self._validate()

    def _project_rows(self, p: np.ndarray) -> np.ndarray:
        omega = p @ self._o_unit
        lam = p - omega[:, None] * self._o_unit
        with np.errstate(divide="ignore", invalid="ignore"):
            tau = _rows_dot(lam, lam) / (omega * omega)
        mu = self.r[0] + tau * (self.r[1] + tau * self.r[2])
        pixels = self._linear_project(p + mu[:, None] * lam)
        pixels[~(omega > 0)] = np.nan
        return pixels

    def _unproject_rows(self, px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ray = _normalize_rows(self._linear_rays(px))
        omega = ray @ self._o_unit
        lam = ray - omega[:, None] * self._o_unit
        with np.errstate(divide="ignore", invalid="ignore"):
            tau = _rows_dot(lam, lam) / (omega * omega)
        k1, k3, k5 = 1.0 + self.r[0], self.r[1] * tau, self.r[2] * tau * tau

        def residual(u: np.ndarray, i: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            u2, c3, c5 = u * u, k3[i], k5[i]
            return u * (k1 + u2 * (c3 + u2 * c5)) - 1.0, k1 + u2 * (3.0 * c3 + 5.0 * u2 * c5)

        u, ok = _newton(residual, 1.0 - (self.r[0] + k3 + k5))
        directions = _normalize_rows(ray - (1.0 - u)[:, None] * lam)
        directions[~(ok & (omega > 0))] = np.nan
        return self.c, directions


@dataclass(frozen=True, eq=False, kw_only=True)
class CAHVORE(_RadialBase):
    """CAHVOR with a moving entrance pupil (E) and a lens linearity (fish-eyes included).

    model_type 1 is perspective (linearity 1), 2 fish-eye (linearity 0), 3 general
    with its own linearity. With E != 0 the model is non-central: ray origins move
    along O with the angle of the ray.
    """

    _VECTORS: ClassVar[tuple[str, ...]] = ("c", "a", "h", "v", "o", "r", "e")
    c: np.ndarray
    a: np.ndarray
    h: np.ndarray
    v: np.ndarray
    o: np.ndarray
    r: np.ndarray
    e: np.ndarray
    model_type: int = 1
    linearity: float = 1.0
    image_size: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        self._validate()
        object.__setattr__(self, "model_type", int(self.model_type))
        object.__setattr__(self, "linearity", float(self.linearity))
        fixed = {1: 1.0, 2: 0.0}
        if self.model_type not in (1, 2, 3):
            raise CameraModelError(f"CAHVORE type must be 1, 2 or 3, got {self.model_type}")
        if not math.isfinite(self.linearity):
            raise CameraModelError(f"CAHVORE linearity is not finite: {self.linearity}")
        if self.model_type in fixed and self.linearity != fixed[self.model_type]:
            raise CameraModelError(
                f"CAHVORE type {self.model_type} has linearity {fixed[self.model_type]:g}, "
                f"got {self.linearity:g}"
            )

    def _pupil_shift(self, theta: np.ndarray) -> np.ndarray:
        """E0 + E1 t^2 + E2 t^4: how far the entrance pupil moves along O, per unit."""
        t2 = theta * theta
        return self.e[0] + t2 * (self.e[1] + t2 * self.e[2])

    def _project_rows(self, p: np.ndarray) -> np.ndarray:
        zeta = p @ self._o_unit
        lam = p - zeta[:, None] * self._o_unit
        l_len = np.sqrt(_rows_dot(lam, lam))
        _, e1, e2 = self.e

        def residual(t: np.ndarray, i: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            sin_t, cos_t = np.sin(t), np.cos(t)
            shift = self._pupil_shift(t)
            z, ll = zeta[i], l_len[i]
            value = z * sin_t - ll * cos_t - (t - sin_t) * shift
            slope = (
                z * cos_t
                + ll * sin_t
                - (1.0 - cos_t) * shift
                - (t - sin_t) * t * (2.0 * e1 + 4.0 * e2 * t * t)
            )
            return value, slope

        theta, ok = _newton(residual, np.arctan2(l_len, zeta))
        lin = self.linearity
        ok &= theta * abs(lin) <= math.pi / 2
        with np.errstate(divide="ignore", invalid="ignore"):
            if lin > 0:
                chi = np.tan(lin * theta) / lin
            elif lin < 0:
                chi = np.sin(lin * theta) / lin
            else:
                chi = theta.copy()
            chi2 = chi * chi
            mu = self.r[0] + chi2 * (self.r[1] + chi2 * self.r[2])
            distorted = (l_len / chi)[:, None] * self._o_unit + (1.0 + mu)[:, None] * lam
        small = theta < _SMALL_ANGLE
        distorted[small] = p[small]
        pixels = self._linear_project(distorted)
        pixels[~ok] = np.nan
        return pixels

    def _unproject_rows(self, px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ray = self._linear_rays(px) / abs(self._ray_scale)
        zeta = ray @ self._o_unit
        lam = ray - zeta[:, None] * self._o_unit
        lam_len = np.sqrt(_rows_dot(lam, lam))
        with np.errstate(divide="ignore", invalid="ignore"):
            chi_image = lam_len / zeta
        r0, r1, r2 = self.r

        def residual(chi: np.ndarray, i: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            c2 = chi * chi
            value = chi * (1.0 + r0 + c2 * (r1 + c2 * r2)) - chi_image[i]
            return value, 1.0 + r0 + c2 * (3.0 * r1 + 5.0 * r2 * c2)

        chi, ok = _newton(residual, chi_image)
        ok &= zeta > 0
        lin = self.linearity
        with np.errstate(divide="ignore", invalid="ignore"):
            if lin > 0:
                theta = np.arctan(lin * chi) / lin
            elif lin < 0:
                theta = np.arcsin(lin * chi) / lin
            else:
                theta = chi
            sin_t = np.sin(theta)
            directions = (sin_t / lam_len)[:, None] * lam + np.cos(theta)[:, None] * self._o_unit
            shift = np.where(theta > _SMALL_ANGLE, theta / sin_t - 1.0, theta * theta / 6.0)
        ok &= np.isfinite(theta)
        small = (zeta > 0) & (chi_image < _SMALL_ANGLE)
        directions[small] = self._o_unit
        ok |= small
        shift = shift * self._pupil_shift(theta)
        origins = self.c + shift[:, None] * self._o_unit
        directions[~ok] = np.nan
        origins[~ok] = np.nan
        return origins, directions


CameraModel = CAHV | CAHVOR | CAHVORE
