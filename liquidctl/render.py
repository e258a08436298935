"""Offscreen rendering of liquid frames to images.

Plain numpy in, ``(H, W, 3) uint8`` images out: nothing here knows about the
simulator.  Frames are drawn with Open3D's Filament-based ``OffscreenRenderer``
(headless; on a machine without a GPU it runs on Mesa's lavapipe Vulkan
driver) through a :class:`liquidctl.camera.Camera`; :mod:`liquidctl.images`
writes them to PNG and mp4.

Conventions
-----------
* World coordinates are metres.  The simulation domain is the box
  ``[0, size[0]] x [0, size[1]] (x [0, size[2]])``; ``+y`` is up (gravity is
  ``-y`` in the bundled scenes).  2D frames live in the plane ``z = 0``.
* Images are ``(H, W, 3) uint8`` RGB arrays, row 0 at the top.
* Pixel coordinates are :mod:`liquidctl.camera`'s (top-left origin, pixel
  centres at integers).

Open3D pitfalls handled here
----------------------------
* Destroying an ``OffscreenRenderer`` that still holds geometry aborts the
  process (Filament ``PreconditionPanic``), and so does destroying one, even
  emptied, while a second one exists (also at the interpreter's exit: a
  process that had rendered two image sizes died with SIGABRT after its
  work).  Creating many renderers leaks memory.  So one renderer lives at a
  time, kept for the whole process: a :class:`FrameRenderer` borrows it and
  rebuilds the scene when another :class:`FrameRenderer` used it last, and a
  new image size replaces it (emptied first).  Not thread safe: render from
  one thread.
* ``OffscreenRenderer.setup_camera(fov, center, eye, up)`` derives the far
  plane from the scene bounding box *and the previous camera position*, which
  can clip everything on the first frame.  The projection is set explicitly
  instead (``scene.camera.set_projection`` with a vertical field of view and
  near/far planes computed from the scene, then ``look_at``).
* Meshes are passed as ``open3d.t.geometry.TriangleMesh``: the legacy
  ``geometry.TriangleMesh`` path leaves the vertex UVs uninitialised, and heap
  garbage there made lavapipe frames ~100x slower (see :func:`_tensor_mesh`).
* Shadow maps render with large triangular artefacts on lavapipe, so the sun
  casts no shadows (``LightingProfile.NO_SHADOWS``).
* With post-processing on (needed for tone mapping), Filament shifts the
  projection by a fraction of a pixel from frame to frame (measured: a small
  marker's centroid has a std of 0.3-0.7 px; with post-processing off it sits
  within 0.01 px of :func:`project`).  Thin features such as the wireframe
  therefore shimmer slightly between otherwise identical frames.
* ``open3d.visualization.gui`` is never imported.
"""

from __future__ import annotations

import contextlib
import os
import sys
from typing import Sequence

import numpy as np

from .camera import Camera, box_corners, default_camera
from .surface import liquid_mesh_3d, liquid_region_2d, signed_volume

__all__ = [
    "FrameRenderer",
    "WATER_RGB",
    "WATER_RGB_2D",
    "PARTICLE_RGB",
    "SOLID_RGB",
]

# Colours are material inputs in [0, 1].  Open3D's unlit mesh shader, its
# point shader and its lit shader map them to output pixels along different
# tone curves, so each has its own value, tuned by eye to the same blue.
#: Base colour of the lit 3D liquid surface.
WATER_RGB = (0.10, 0.42, 0.85)
#: Colour of the unlit 2D liquid region (renders close to the lit 3D blue).
WATER_RGB_2D = (0.40, 0.64, 1.0)
#: Colour of particles when no velocities are given.
PARTICLE_RGB = (0.03, 0.15, 0.70)
#: Base colour of solid obstacles (3D lit; 2D unlit uses SOLID_RGB_2D).
SOLID_RGB = (0.62, 0.62, 0.60)
SOLID_RGB_2D = (0.55, 0.55, 0.53)
#: Colour of the domain wireframe.
BOX_RGB = (0.25, 0.27, 0.30)
#: Default background (light, so blue liquid and the dark box both read well).
BACKGROUND_RGB = (0.96, 0.965, 0.97)

# Speed colour map for particle mode: slow = navy, medium = azure, fast =
# light cyan (stays visible on the light background).
_SPEED_STOPS = np.array([0.0, 0.5, 1.0])
_SPEED_COLORS = np.array(
    [[0.015, 0.06, 0.30], [0.04, 0.22, 0.85], [0.12, 0.75, 1.00]]
)


# --------------------------------------------------------------------------
# Geometry helpers (numpy only)
# --------------------------------------------------------------------------


def _speed_colors(v: np.ndarray, vmax: float | None) -> np.ndarray:
    """(N, dim) velocities (m/s) -> (N, 3) float RGB in [0, 1]."""
    s = np.linalg.norm(np.asarray(v, dtype=np.float64), axis=1)
    if vmax is None:
        vmax = float(np.percentile(s, 98)) if len(s) else 1.0
    vmax = max(vmax, 1e-9)
    t = np.clip(s / vmax, 0.0, 1.0)
    return np.stack([np.interp(t, _SPEED_STOPS, _SPEED_COLORS[:, c]) for c in range(3)], 1)


def _as3(x: np.ndarray, z: float = 0.0) -> np.ndarray:
    """(N, 2) or (N, 3) positions -> (N, 3) float64 (2D gets z = ``z``)."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] not in (2, 3):
        raise ValueError(f"positions must have shape (N, 2) or (N, 3), got {x.shape}")
    if x.shape[1] == 2:
        x = np.concatenate([x, np.full((len(x), 1), z)], 1)
    return x


# --------------------------------------------------------------------------
# Open3D plumbing
# --------------------------------------------------------------------------

_SLOT: dict = {"size": None, "renderer": None, "owner": None}


def _offscreen(width: int, height: int) -> dict:
    """The process's one renderer, made ``width`` × ``height`` pixels.

    Returns the slot ``{"size": (w, h), "renderer": OffscreenRenderer, "owner": object|None}``;
    a different size than the last call's empties and replaces the renderer (its owner, if any,
    rebuilds its scene when it draws next). See the module docstring.
    """
    key = (int(width), int(height))
    if _SLOT["size"] != key:
        import gc

        import open3d as o3d
        from open3d.visualization import rendering

        if _SLOT["renderer"] is not None:
            _SLOT["renderer"].scene.clear_geometry()
            _SLOT.update(renderer=None, size=None, owner=None)
            gc.collect()                 # the old one is gone before the new one exists
        # Open3D's start-up notes (a GLFW warning with no X server) and Filament's engine banner go
        # to stdout, which is the program's own: keep Open3D's errors, drop the banner
        o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
        with _quiet_stdout():
            _SLOT.update(renderer=rendering.OffscreenRenderer(key[0], key[1]), size=key, owner=None)
    return _SLOT


@contextlib.contextmanager
def _quiet_stdout():
    """Send what native code writes to file descriptor 1 to /dev/null for the duration."""
    sys.stdout.flush()
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


def _scratch(width: int, height: int):
    """A pooled renderer with an empty scene and no owner (used by tests)."""
    slot = _offscreen(width, height)
    slot["renderer"].scene.clear_geometry()
    slot["owner"] = None
    return slot["renderer"]


def _apply_camera(renderer, camera: Camera, near: float, far: float) -> None:
    """Point an OffscreenRenderer's scene camera like ``camera``.

    near, far : clip distances in metres along the view direction.
    """
    from open3d.visualization import rendering

    if (camera.width, camera.height) != (renderer_size := _renderer_size(renderer)):
        raise ValueError(f"camera is {camera.width}x{camera.height}, renderer {renderer_size}")
    cam = renderer.scene.camera
    cam.set_projection(
        float(camera.fov_deg),
        camera.width / camera.height,
        float(near),
        float(far),
        rendering.Camera.FovType.Vertical,
    )
    cam.look_at(
        np.asarray(camera.target, np.float32),
        np.asarray(camera.eye, np.float32),
        np.asarray(camera.up, np.float32),
    )


def _renderer_size(renderer) -> tuple[int, int]:
    if _SLOT["renderer"] is not renderer:
        raise ValueError("not the pooled renderer")
    return _SLOT["size"]


def _near_far(camera: Camera, pts: np.ndarray) -> tuple[float, float]:
    """Clip planes (metres) that bracket ``pts`` (M, 3) as seen by ``camera``."""
    _, _, fwd = camera.basis()
    depth = (pts - np.asarray(camera.eye, dtype=np.float64)) @ fwd
    dmax = float(depth.max()) if len(depth) else 1.0
    dmin = float(depth.min()) if len(depth) else 0.1
    far = max(dmax, 1e-3) * 1.5 + 1e-3
    near = max(dmin * 0.5, far * 1e-4)
    return near, far


def _tensor_mesh(vertices: np.ndarray, triangles: np.ndarray):
    """``open3d.t.geometry.TriangleMesh`` with vertex normals.

    vertices : (V, 3) metres; triangles : (T, 3) int, counter-clockwise seen
    from the front.

    Why the tensor type: for a legacy ``geometry.TriangleMesh`` without UVs,
    Open3D 0.20 builds the Filament vertex buffer with a UV0 attribute whose
    bytes are left uninitialised (``malloc``).  Whatever garbage the heap held
    -- e.g. freed numpy/skimage arrays -- then reaches the shaders as texture
    coordinates, and on lavapipe a frame that normally takes 0.3 s took 30-60 s
    (measured; same image).  The tensor path zero-fills missing UVs.
    """
    import open3d as o3d

    m = o3d.t.geometry.TriangleMesh()
    m.vertex.positions = o3d.core.Tensor(np.ascontiguousarray(vertices, dtype=np.float32))
    m.triangle.indices = o3d.core.Tensor(np.ascontiguousarray(triangles, dtype=np.int32))
    m.compute_vertex_normals()
    return m


def _render_image(renderer) -> np.ndarray:
    img = np.array(renderer.render_to_image(), copy=True)
    if img.ndim == 3 and img.shape[2] == 4:
        img = img[..., :3]
    return np.ascontiguousarray(img, dtype=np.uint8)


# --------------------------------------------------------------------------
# FrameRenderer
# --------------------------------------------------------------------------


class FrameRenderer:
    """Renders liquid frames of one scene to RGB images.

    Parameters
    ----------
    dim : 2 or 3.
    size : domain extent in metres, length ``dim``; the domain is [0, size].
    camera : :class:`Camera`, or None for :func:`default_camera`.  When given,
        its ``width``/``height`` define the image size (``width``/``height``
        arguments are then ignored).
    mode : ``"surface"`` -- the zero set of ``phi`` as a lit water-blue mesh
        (3D: marching cubes; 2D: the filled region ``phi < 0``); falls back to
        particles when ``phi`` is not given.  ``"particles"`` -- one point per
        particle, coloured by speed when ``v`` is given.
    solid_mesh : None, or ``(vertices (V, 3) float metres, triangles (T, 3)
        int)`` drawn in neutral grey (2D: (V, 2) vertices are accepted, drawn
        at z = 0); :meth:`set_solid_mesh` replaces it (moving solids).
    width, height : image size in pixels (when ``camera`` is None).
    point_size : particle size in pixels (default ``max(2, 3 * height / 540)``).
    background : RGB in [0, 1].
    show_box : draw the domain boundary as a thin wireframe.
    speed_max : speed (m/s) mapped to the top of the colour map in particle
        mode; None = 98th percentile of each frame's speeds.

    Notes
    -----
    One Open3D renderer per image size is shared by the whole process (see
    the module docstring); use from a single thread.
    """

    def __init__(
        self,
        dim: int,
        size: Sequence[float],
        camera: Camera | None = None,
        mode: str = "surface",
        solid_mesh: tuple[np.ndarray, np.ndarray] | None = None,
        width: int = 960,
        height: int = 540,
        *,
        point_size: float | None = None,
        background: Sequence[float] = BACKGROUND_RGB,
        show_box: bool = True,
        speed_max: float | None = None,
    ):
        if dim not in (2, 3):
            raise ValueError(f"dim must be 2 or 3, got {dim}")
        if mode not in ("surface", "particles"):
            raise ValueError(f"mode must be 'surface' or 'particles', got {mode!r}")
        self.dim = dim
        self.size = np.asarray(size, dtype=np.float64).reshape(-1)
        if self.size.shape[0] != dim:
            raise ValueError(f"size must have length {dim}, got {self.size}")
        self.camera = camera if camera is not None else default_camera(dim, self.size, width, height)
        self.width, self.height = int(self.camera.width), int(self.camera.height)
        self.mode = mode
        self.point_size = (float(point_size) if point_size is not None
                           else max(2.0, 3.0 * self.height / 540.0))
        self.background = tuple(float(c) for c in background)
        self.show_box = show_box
        self.speed_max = speed_max
        self._solid = self._checked_solid(solid_mesh)
        pts = [box_corners(np.append(self.size, 0.0) if dim == 2 else self.size)]
        if self._solid is not None and len(self._solid[0]):
            pts.append(self._solid[0])
        self._near, self._far = _near_far(self.camera, np.concatenate(pts, 0))

    @property
    def _slot(self) -> dict:
        """The shared renderer's slot (this renderer's scene while ``owner`` is self)."""
        return _SLOT

    def _checked_solid(self, mesh):
        if mesh is None:
            return None
        sv, st = mesh
        sv = _as3(np.asarray(sv, dtype=np.float64))
        st = np.asarray(st, dtype=np.int32).reshape(-1, 3)
        if len(st) and (st.min() < 0 or st.max() >= len(sv)):
            raise ValueError("solid_mesh triangle index out of range")
        if self.dim == 3 and signed_volume(sv, st) < 0:
            st = st[:, ::-1].copy()  # e.g. marching cubes' default winding: turn outward
        return sv, st

    def set_solid_mesh(self, mesh: tuple[np.ndarray, np.ndarray] | None) -> None:
        """Replace the solids drawn from the next frame on (moving solids: each frame's pose), same
        form as the constructor's ``solid_mesh``.  The near and far planes stay those of the first
        pose (solids move inside the domain, whose box sets them)."""
        self._solid = self._checked_solid(mesh)
        if self._slot["owner"] is self:
            sc = self._slot["renderer"].scene
            if sc.has_geometry("solid"):
                sc.remove_geometry("solid")
            self._add_solid(sc)

    def _add_solid(self, sc) -> None:
        if self._solid is not None and len(self._solid[1]):
            sv, st = self._solid
            if self.dim == 2:  # just in front of the liquid to avoid z-fighting
                sv = sv.copy()
                sv[:, 2] += 1e-4 * float(self.size.max())
            sc.add_geometry("solid", _tensor_mesh(sv, st), self._mats[1])

    # -- scene set-up -----------------------------------------------------

    def _materials(self):
        from open3d.visualization import rendering

        water = rendering.MaterialRecord()
        solid = rendering.MaterialRecord()
        if self.dim == 3:
            water.shader = "defaultLit"
            water.base_color = (*WATER_RGB, 1.0)
            water.base_roughness = 0.25
            water.base_reflectance = 0.6
            solid.shader = "defaultLit"
            solid.base_color = (*SOLID_RGB, 1.0)
            solid.base_roughness = 0.8
        else:
            water.shader = "defaultUnlit"
            water.base_color = (*WATER_RGB_2D, 1.0)
            solid.shader = "defaultUnlit"
            solid.base_color = (*SOLID_RGB_2D, 1.0)
        points = rendering.MaterialRecord()
        points.shader = "defaultUnlit"
        points.point_size = self.point_size
        points.base_color = (1.0, 1.0, 1.0, 1.0)
        line = rendering.MaterialRecord()
        line.shader = "unlitLine"
        line.line_width = max(1.0, 1.5 * self.height / 540.0)  # pixels
        line.base_color = (*BOX_RGB, 1.0)
        return water, solid, points, line

    def _setup_static(self) -> None:
        """(Re)build background, lights, box and solids in the pooled scene."""
        import open3d as o3d
        from open3d.visualization import rendering

        r = self._slot["renderer"]
        sc = r.scene
        sc.clear_geometry()
        sc.set_background([*self.background, 1.0])
        sc.show_axes(False)
        sc.view.set_post_processing(True)  # tone mapping + FXAA (tests may turn it off)
        self._mats = self._materials()
        line_mat = self._mats[3]
        # Shadow maps come out with large triangular artefacts on lavapipe
        # (all of SOFT/MED/HARD/DARK_SHADOWS), so the sun casts no shadows.
        sun = [-0.35, -1.0, -0.55] if self.dim == 3 else [0.0, 0.0, -1.0]
        sc.set_lighting(rendering.Open3DScene.LightingProfile.NO_SHADOWS,
                        np.array(sun, np.float32))
        if self.show_box:
            if self.dim == 3:
                corners = box_corners(self.size)
                edges = [(a, b) for a in range(8) for b in range(a + 1, 8)
                         if bin(a ^ b).count("1") == 1]
            else:
                sx, sy = self.size
                corners = np.array([[0, 0, 0], [sx, 0, 0], [sx, sy, 0], [0, sy, 0]], float)
                edges = [(0, 1), (1, 2), (2, 3), (3, 0)]
            ls = o3d.geometry.LineSet(o3d.utility.Vector3dVector(corners),
                                      o3d.utility.Vector2iVector(np.array(edges, np.int32)))
            ls.colors = o3d.utility.Vector3dVector(np.tile(BOX_RGB, (len(edges), 1)))
            sc.add_geometry("box", ls, line_mat)
        self._add_solid(sc)
        self._slot["owner"] = self

    # -- per frame ----------------------------------------------------------

    def render(
        self,
        x: np.ndarray,
        phi: np.ndarray | None = None,
        dx: float | None = None,
        v: np.ndarray | None = None,
    ) -> np.ndarray:
        """Render one frame.

        Parameters
        ----------
        x : (N, dim) float particle positions, metres.
        phi : level set for ``mode="surface"``: (nx, ny, nz) in 3D, (nx, ny)
            in 2D, sampled at cell centres ((index + 0.5) * dx), negative
            inside the liquid, metres.  Ignored in particle mode; without it
            surface mode draws particles.
        dx : cell size in metres; default ``size[0] / phi.shape[0]``.
        v : optional (N, dim) particle velocities, m/s, for speed colouring
            in particle mode (and in the particle fallback).

        Returns
        -------
        (height, width, 3) uint8 RGB image.
        """
        import open3d as o3d

        x = np.asarray(x, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != self.dim:
            raise ValueError(f"x must have shape (N, {self.dim}), got {x.shape}")
        if v is not None:
            v = np.asarray(v, dtype=np.float64)
            if v.shape != x.shape:
                raise ValueError(f"v must have shape {x.shape}, got {v.shape}")
        if _offscreen(self.width, self.height)["owner"] is not self:
            self._setup_static()
        r = self._slot["renderer"]
        sc = r.scene
        if sc.has_geometry("liquid"):
            sc.remove_geometry("liquid")
        water_mat, _, point_mat, _ = self._mats

        mesh = None
        if self.mode == "surface" and phi is not None:
            phi = np.asarray(phi, dtype=np.float64)
            if self.dim == 3 and phi.ndim != 3:
                raise ValueError(f"3D phi must have shape (nx, ny, nz), got {phi.shape}")
            if self.dim == 2:
                if phi.ndim == 3 and phi.shape[2] == 1:
                    phi = phi[:, :, 0]
                if phi.ndim != 2:
                    raise ValueError(f"2D phi must have shape (nx, ny), got {phi.shape}")
            h = float(dx) if dx is not None else float(self.size[0]) / phi.shape[0]
            mesh = (liquid_mesh_3d if self.dim == 3 else liquid_region_2d)(phi, h)
            if mesh is not None:
                sc.add_geometry("liquid", _tensor_mesh(*mesh), water_mat)
        elif len(x):
            pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(_as3(x)))
            if v is not None:
                cols = _speed_colors(v, self.speed_max)
            else:
                cols = np.tile(np.asarray(PARTICLE_RGB), (len(x), 1))
            pc.colors = o3d.utility.Vector3dVector(cols)
            sc.add_geometry("liquid", pc, point_mat)

        _apply_camera(r, self.camera, self._near, self._far)
        return _render_image(r)

    def close(self) -> None:
        """Empty the shared scene if this renderer owns it (optional)."""
        if self._slot["owner"] is self:
            self._slot["renderer"].scene.clear_geometry()
            self._slot["owner"] = None

    def __enter__(self) -> "FrameRenderer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
