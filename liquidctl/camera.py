"""The pinhole camera shared by the renderer, the editor's picking and the sessions' pixel strokes.

World coordinates are metres, ``+y`` up; 2D frames lie in the plane ``z = 0``.  Pixel coordinates
``(u, v)`` are measured from the top-left corner, ``u`` right and ``v`` down, with the centre of the
pixel in column ``j`` / row ``i`` at ``(u, v) = (j, i)``, so they index an ``(H, W, 3)`` image array
directly: ``image[round(v), round(u)]``.  Plain numpy: nothing here needs Open3D.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

__all__ = ["Camera", "project", "default_camera", "box_corners"]


@dataclass
class Camera:
    """Pinhole camera.

    Attributes
    ----------
    eye, target, up : 3-tuples of float, metres (``up`` is a direction and
        need not be orthogonal to the view direction; it is re-orthogonalised).
    fov_deg : vertical field of view in degrees (full angle, top to bottom).
    width, height : image size in pixels.  Pixels are square, so the
        horizontal field of view follows from the aspect ratio.
    """

    eye: tuple
    target: tuple
    up: tuple
    fov_deg: float = 45.0
    width: int = 960
    height: int = 540

    def to_json(self) -> dict:
        """The camera object of a session's screen edits and of ``render --camera`` (docs/formats.md)."""
        return {"eye": [float(c) for c in self.eye], "target": [float(c) for c in self.target],
                "up": [float(c) for c in self.up], "fov_deg": float(self.fov_deg),
                "width": int(self.width), "height": int(self.height)}

    def basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Orthonormal camera frame ``(right, true_up, forward)``, each (3,)."""
        eye = np.asarray(self.eye, dtype=np.float64)
        fwd = np.asarray(self.target, dtype=np.float64) - eye
        n = np.linalg.norm(fwd)
        if n == 0:
            raise ValueError("camera eye and target coincide")
        fwd /= n
        right = np.cross(fwd, np.asarray(self.up, dtype=np.float64))
        n = np.linalg.norm(right)
        if n < 1e-12:
            raise ValueError("camera up is parallel to the view direction")
        right /= n
        true_up = np.cross(right, fwd)
        return right, true_up, fwd

    @property
    def focal_px(self) -> float:
        """Focal length in pixels (same horizontally and vertically)."""
        return 0.5 * self.height / np.tan(np.radians(self.fov_deg) / 2.0)


def project(camera: Camera, points: np.ndarray) -> np.ndarray:
    """Project world points to pixel coordinates.

    Parameters
    ----------
    camera : the :class:`Camera`.
    points : (N, 3) float array of world positions in metres (a single (3,)
        point is accepted and gives a (2,) result).

    Returns
    -------
    (N, 2) float64 array of ``(u, v)`` pixel coordinates: ``u`` right, ``v``
    down from the top-left, pixel centres at integer values (see the module
    docstring).  Points on or behind the camera's image plane give NaN.
    """
    p = np.asarray(points, dtype=np.float64)
    single = p.ndim == 1
    p = np.atleast_2d(p)
    if p.shape[-1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {p.shape}")
    right, up, fwd = camera.basis()
    d = p - np.asarray(camera.eye, dtype=np.float64)
    xc, yc, zc = d @ right, d @ up, d @ fwd
    f = camera.focal_px
    with np.errstate(divide="ignore", invalid="ignore"):
        u = 0.5 * camera.width + f * xc / zc - 0.5
        v = 0.5 * camera.height - f * yc / zc - 0.5
    bad = zc <= 0
    u[bad] = np.nan
    v[bad] = np.nan
    out = np.stack([u, v], axis=-1)
    return out[0] if single else out


def box_corners(size: np.ndarray) -> np.ndarray:
    """(8, 3) corners of the box [0, size] (size of length 3)."""
    idx = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], float)
    return idx * size[None, :]


def default_camera(
    dim: int, size: Sequence[float], width: int = 960, height: int = 540
) -> Camera:
    """A camera that frames the whole domain ``[0, size]``.

    Parameters
    ----------
    dim : 2 or 3.
    size : domain extent in metres, length ``dim``.
    width, height : image size in pixels.

    Returns
    -------
    3D: a three-quarter view from the front-right, above the box (``+y`` up),
    looking at the box centre, with the 8 corners filling ~90 % of the frame.
    2D: a straight-on view of the ``z = 0`` plane from ``+z`` (``x`` right,
    ``y`` up) with the rectangle filling ~92 % of the frame.
    """
    size = np.asarray(size, dtype=np.float64).reshape(-1)
    if size.shape[0] != dim or dim not in (2, 3):
        raise ValueError(f"size must have length dim (2 or 3), got dim={dim}, size={size}")
    fov = 45.0
    t = np.tan(np.radians(fov) / 2.0)
    aspect = width / height
    if dim == 2:
        cx, cy = size / 2.0
        fill = 0.92
        dist = max(size[1] / 2.0 / t, size[0] / 2.0 / (t * aspect)) / fill
        return Camera(
            eye=(float(cx), float(cy), float(dist)),
            target=(float(cx), float(cy), 0.0),
            up=(0.0, 1.0, 0.0),
            fov_deg=fov,
            width=width,
            height=height,
        )
    direction = np.array([0.55, 0.45, 1.0])  # front-right, above
    direction /= np.linalg.norm(direction)
    up = (0.0, 1.0, 0.0)
    corners = box_corners(size)
    target = size / 2.0

    def make(tgt: np.ndarray, dist: float) -> Camera:
        return Camera(tuple(map(float, tgt + dist * direction)), tuple(map(float, tgt)), up,
                      fov, width, height)

    def extent(cam: Camera) -> tuple[float, np.ndarray]:
        """Largest |offset| of a corner from the image centre (1 = frame
        edge) and the centre of the corners' pixel bounding box."""
        uv = project(cam, corners) + 0.5
        if not np.all(np.isfinite(uv)):
            return np.inf, np.zeros(2)
        half = np.array([width / 2.0, height / 2.0])
        return float(np.max(np.abs(uv - half) / half)), 0.5 * (uv.min(0) + uv.max(0)) - half

    radius = 0.5 * float(np.linalg.norm(size))
    dist = radius
    for _ in range(3):  # fit the distance, then re-centre the box in the frame
        lo, hi = radius * 1.01, radius / np.sin(np.radians(fov) / 2.0 * min(1.0, aspect)) * 4
        for _ in range(50):  # extent decreases with distance: bisect to 0.9
            mid = 0.5 * (lo + hi)
            if extent(make(target, mid))[0] > 0.9:
                lo = mid
            else:
                hi = mid
        dist = hi
        cam = make(target, dist)
        _, off = extent(cam)
        right, cam_up, _ = cam.basis()
        target = target + (off[0] * right - off[1] * cam_up) * dist / cam.focal_px
    return make(target, dist)
