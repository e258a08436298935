"""Open3D geometry and materials for the editor's 3D view (no widgets here).

Liquid surfaces and solids are ``open3d.t.geometry.TriangleMesh`` (the
legacy mesh renders ~100x slower on lavapipe, see liquidctl.render), strokes
``LineSet`` with the ``unlitLine`` shader. 2D scenes lie in the z = 0 plane,
viewed from +z; each layer sits a little in front of the one below it.

3D surfaces are drawn unlit with their shading baked into vertex colours
(:func:`shade`: one diffuse light and a highlight for a view from the
default camera's side). On a CPU rasteriser Filament's lit shader with
tone mapping makes a window-sized frame several times dearer than this
(bench/gui_bench.py measures both offscreen), and the window must keep
drawing while a solve runs; the final renders of ``liquidctl render``
keep the lit shader.
"""
from __future__ import annotations

import numpy as np
import open3d as o3d
from open3d.visualization import rendering

from liquidctl.camera import default_camera
from liquidctl.render import (
    BACKGROUND_RGB,
    BOX_RGB,
    PARTICLE_RGB,
    SOLID_RGB,
    SOLID_RGB_2D,
    WATER_RGB,
    WATER_RGB_2D,
    _as3,
    _tensor_mesh,
)

STROKE_RGB = {"free_surface": (0.95, 0.15, 0.10), "boundary": (0.10, 0.70, 0.20),
              "medial": (0.65, 0.20, 0.85), "drag": (1.0, 0.55, 0.0), "patch": (0.95, 0.30, 0.65),
              "velocity": (0.10, 0.55, 1.0)}
PREVIEW_RGB = (1.0, 0.50, 0.05)
GHOST_RGB = (0.15, 0.15, 0.18)
LIFTED_RGB = (0.95, 0.85, 0.10)

#: z of each 2D layer, in units of the domain's largest extent
LAYER_Z = {"liquid": 0.0, "ghost": 0.001, "particles": 0.002, "preview": 0.003, "solid": 0.004,
           "stroke": 0.006, "box": 0.0}


def background():
    return [*BACKGROUND_RGB, 1.0]


def materials(dim: int, point_size: float = 4.0, line_width: float = 3.0) -> dict:
    def mat(shader, color, **kw):
        m = rendering.MaterialRecord()
        m.shader = shader
        m.base_color = (*color, kw.pop("alpha", 1.0))
        for k, v in kw.items():
            setattr(m, k, v)
        return m

    white = (1.0, 1.0, 1.0)                        # 3D surfaces carry their colour per vertex
    return {
        "water": mat("defaultUnlit", white if dim == 3 else WATER_RGB_2D),
        "water_lod": mat("defaultUnlit", white if dim == 3 else WATER_RGB_2D),
        # (Open3D 0.20's defaultUnlitTransparency segfaults on add_geometry; the lit one works)
        "ghost": mat("defaultLitTransparency", GHOST_RGB, alpha=0.35),
        "ghost_points": mat("defaultUnlit", (1.0, 1.0, 1.0), point_size=max(1.0, point_size - 1)),
        "solid": mat("defaultUnlit", white if dim == 3 else SOLID_RGB_2D),
        "points": mat("defaultUnlit", (1.0, 1.0, 1.0), point_size=point_size),
        "preview": mat("defaultUnlit", (1.0, 1.0, 1.0), point_size=point_size + 3),
        "lifted": mat("defaultUnlit", (1.0, 1.0, 1.0), point_size=point_size + 1),
        "box": mat("unlitLine", BOX_RGB, line_width=1.5),
        "stroke": mat("unlitLine", (1.0, 1.0, 1.0), line_width=line_width),
    }


def _z(points, dim: int, layer: str, size) -> np.ndarray:
    p = _as3(np.asarray(points, dtype=np.float64))
    if dim == 2:
        p = p.copy()
        p[:, 2] += LAYER_Z[layer] * float(max(size))
    return p


def point_cloud(x, dim: int, size, layer: str, color) -> o3d.geometry.PointCloud:
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(_z(x, dim, layer, size)))
    pc.colors = o3d.utility.Vector3dVector(np.tile(np.asarray(color, np.float64), (len(pc.points), 1)))
    return pc


#: unit vector toward the light of the baked shading (world, y up)
LIGHT = np.array([-0.35, 1.0, 0.55]) / np.linalg.norm([-0.35, 1.0, 0.55])


def shade(mesh, rgb, size) -> None:
    """Bake Lambert shading plus a Blinn highlight into ``mesh``'s vertex colours (in place).

    colour = rgb·(0.3 + 0.7 max(0, n·l)) + 0.45 max(0, n·h)^40, l = :data:`LIGHT`,
    h the half vector of l and the direction toward the default camera of a domain of ``size``.
    """
    cam = default_camera(3, size, 4, 3)
    v = np.subtract(cam.eye, cam.target)
    h = LIGHT + v / np.linalg.norm(v)
    h /= np.linalg.norm(h)
    n = mesh.vertex.normals.numpy().astype(np.float64)
    c = np.asarray(rgb, np.float64) * (0.3 + 0.7 * np.clip(n @ LIGHT, 0, 1))[:, None] \
        + 0.45 * (np.clip(n @ h, 0, 1) ** 40)[:, None]
    mesh.vertex.colors = o3d.core.Tensor(np.clip(c, 0, 1).astype(np.float32))


def surface(mesh, dim: int, size, layer: str = "liquid", rgb=WATER_RGB):
    verts, tris = mesh
    m = _tensor_mesh(_z(verts, dim, layer, size), tris)
    if dim == 3 and layer != "ghost":
        shade(m, rgb, size)
    return m


def polyline(points, dim: int, size, color, layer: str = "stroke") -> o3d.geometry.LineSet:
    p = _z(points, dim, layer, size)
    n = len(p)
    lines = np.stack([np.arange(n - 1), np.arange(1, n)], 1) if n > 1 else np.zeros((0, 2), np.int32)
    ls = o3d.geometry.LineSet(o3d.utility.Vector3dVector(p), o3d.utility.Vector2iVector(lines.astype(np.int32)))
    ls.colors = o3d.utility.Vector3dVector(np.tile(np.asarray(color, np.float64), (max(len(lines), 0), 1)))
    return ls


def wireframe(vertices, faces, color) -> o3d.geometry.LineSet:
    """The edges of a triangle mesh (vertices (V, 3) m, faces (F, 3)), each edge once."""
    F = np.asarray(faces, dtype=np.int64)
    e = np.unique(np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1), axis=0)
    ls = o3d.geometry.LineSet(o3d.utility.Vector3dVector(np.asarray(vertices, np.float64)),
                              o3d.utility.Vector2iVector(e.astype(np.int32)))
    ls.colors = o3d.utility.Vector3dVector(np.tile(np.asarray(color, np.float64), (len(e), 1)))
    return ls


def arrow(a, b, dim: int, size, color, view_dir=(0.0, 0.0, -1.0)) -> o3d.geometry.LineSet:
    """A drag drawn as a shaft from a to b with a head at b (the head lies across the view)."""
    pa, pb = _z([a], dim, "stroke", size)[0], _z([b], dim, "stroke", size)[0]
    d = pb - pa
    L = float(np.linalg.norm(d))
    pts = [pa, pb]
    if L > 1e-9:
        d /= L
        side = np.cross(d, np.asarray(view_dir, np.float64))
        if np.linalg.norm(side) < 1e-9:
            side = np.cross(d, [0.0, 1.0, 0.0])
        side /= max(np.linalg.norm(side), 1e-12)
        head = 0.25 * L
        pts += [pb - head * d + 0.5 * head * side, pb - head * d - 0.5 * head * side]
    lines = [[0, 1]] + ([[1, 2], [1, 3]] if len(pts) == 4 else [])
    ls = o3d.geometry.LineSet(o3d.utility.Vector3dVector(np.asarray(pts)), o3d.utility.Vector2iVector(lines))
    ls.colors = o3d.utility.Vector3dVector(np.tile(np.asarray(color, np.float64), (len(lines), 1)))
    return ls


def circle(centre, radius: float, dim: int, size, color, view_dir=(0.0, 0.0, -1.0), n: int = 32):
    """A circle of ``radius`` m about ``centre`` (a velocity edit's region), in the plane facing ``view_dir``
    (2D: the drawing plane)."""
    c = _z([centre], dim, "stroke", size)[0]
    f = np.asarray(view_dir, np.float64) if dim == 3 else np.array([0.0, 0.0, 1.0])
    f = f / max(np.linalg.norm(f), 1e-12)
    a = np.cross(f, [0.0, 1.0, 0.0] if abs(f[1]) < 0.9 else [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(f, a)
    t = np.linspace(0, 2 * np.pi, n + 1)
    pts = c + radius * (np.cos(t)[:, None] * a + np.sin(t)[:, None] * b)
    lines = np.stack([np.arange(n), np.arange(1, n + 1)], 1).astype(np.int32)
    ls = o3d.geometry.LineSet(o3d.utility.Vector3dVector(pts), o3d.utility.Vector2iVector(lines))
    ls.colors = o3d.utility.Vector3dVector(np.tile(np.asarray(color, np.float64), (n, 1)))
    return ls


def band(points, radius: float, dim: int, size, color, view_dir=(0.0, 0.0, -1.0)) -> o3d.geometry.LineSet:
    """The sides of a band ``radius`` m either side of a polyline (points (P, d) m), in the plane facing
    ``view_dir``: with circles at its ends, the outline of a brushed velocity region."""
    p = _z(points, dim, "stroke", size)
    f = np.asarray(view_dir, np.float64) if dim == 3 else np.array([0.0, 0.0, 1.0])
    seg = np.diff(p, axis=0)
    side = np.cross(seg, f)
    side /= np.maximum(np.linalg.norm(side, axis=1, keepdims=True), 1e-12)
    ends = np.concatenate([p[:-1] + radius * side, p[1:] + radius * side, p[:-1] - radius * side,
                           p[1:] - radius * side])
    m = len(seg)
    lines = np.concatenate([np.stack([np.arange(m), np.arange(m, 2 * m)], 1),
                            np.stack([np.arange(2 * m, 3 * m), np.arange(3 * m, 4 * m)], 1)]).astype(np.int32)
    ls = o3d.geometry.LineSet(o3d.utility.Vector3dVector(ends), o3d.utility.Vector2iVector(lines))
    ls.colors = o3d.utility.Vector3dVector(np.tile(np.asarray(color, np.float64), (len(lines), 1)))
    return ls


def box(dim: int, size) -> o3d.geometry.LineSet:
    s = np.asarray(size, dtype=np.float64)
    if dim == 3:
        corners = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], float) * s
        edges = [(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1]
    else:
        corners = np.array([[0, 0, 0], [s[0], 0, 0], [s[0], s[1], 0], [0, s[1], 0]], float)
        edges = [(0, 1), (1, 2), (2, 3), (3, 0)]
    ls = o3d.geometry.LineSet(o3d.utility.Vector3dVector(corners),
                              o3d.utility.Vector2iVector(np.array(edges, np.int32)))
    ls.colors = o3d.utility.Vector3dVector(np.tile(BOX_RGB, (len(edges), 1)))
    return ls


def solid(mesh, dim: int, size):
    verts, tris = mesh
    return surface((verts, np.asarray(tris, np.int32)), dim, size, "solid", SOLID_RGB)


#: a 3D surface with more triangles than this also gets a level-of-detail version (:func:`lod_mesh`)
LOD_MIN_TRIANGLES = 20000
#: its vertices are clustered in cubes this many mesh edges wide
LOD_CELLS = 3.0


def lod_mesh(mesh, cells: float = LOD_CELLS):
    """A coarse version of a surface (vertices (V, 3) m, triangles (T, 3)) for the window to draw while the
    view moves or a job runs: vertices clustered in cubes ``cells`` times the median edge length wide
    (Open3D's simplify_vertex_clustering, the cluster's mean position). Returns (vertices, triangles).

    On lavapipe a frame's cost grows with the triangles drawn (measured offscreen on the 1.3M-particle
    tank: 40k triangles about 2.5x the empty scene's cost, 2.3k about 1.2x)."""
    verts, tris = mesh
    V = np.asarray(verts, dtype=np.float64)
    T = np.asarray(tris, dtype=np.int64)
    h = float(np.median(np.linalg.norm(V[T[:, 0]] - V[T[:, 1]], axis=1)))
    legacy = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(V), o3d.utility.Vector3iVector(T.astype(np.int32)))
    c = legacy.simplify_vertex_clustering(voxel_size=cells * h,
                                          contraction=o3d.geometry.SimplificationContraction.Average)
    return np.asarray(c.vertices), np.asarray(c.triangles)


def frame_geometry(view, dim: int, size, surface_on: bool, particles_on: bool, ghost: bool = False,
                   lod: bool = True) -> list:
    """[(geometry, material name)] of one frame's liquid (a gui.actions.FrameView). A large 3D surface
    comes twice: in full ("water") and coarse ("water_lod"); the window shows one of them."""
    if ghost:
        if surface_on and view.mesh is not None:
            return [(surface(view.mesh, dim, size, "ghost"), "ghost")]
        return [(point_cloud(view.x, dim, size, "ghost", GHOST_RGB), "ghost_points")]
    out = []
    if surface_on and view.mesh is not None:
        out.append((surface(view.mesh, dim, size, "liquid"), "water"))
        if lod and dim == 3 and len(view.mesh[1]) > LOD_MIN_TRIANGLES:
            out.append((surface(lod_mesh(view.mesh), dim, size, "liquid"), "water_lod"))
    if particles_on or view.mesh is None:
        out.append((point_cloud(view.x, dim, size, "particles", PARTICLE_RGB), "points"))
    return out
