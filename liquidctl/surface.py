"""Surface meshes of the liquid and of the solids: the one home of meshing.

The renderer (liquidctl.render, liquidctl.render_sequence), screen-input
lifting (liquidctl.lift), level-set rendering and export (liquidctl.export)
all mesh through here, so every consumer sees the same surface. Nothing here
imports another liquidctl module (only sim/, numpy, skimage and pyvista), which keeps
the import graph free of cycles.

Conventions: a level set φ is sampled at cell centres of a grid of spacing
dx (m) whose minimum corner is at ``origin`` (m, default 0): cell
(i, j, k) has centre origin + (i + ½, j + ½, k + ½)·dx. φ is a signed
distance, negative inside the liquid. Meshes are (vertices (V, 3) float64 m,
triangles (T, 3) int32), wound counter-clockwise seen from outside.
"""
from __future__ import annotations

import numpy as np
import torch


def pad_closed(phi: np.ndarray) -> np.ndarray:
    """Pad a level set by one cell on every side so that its zero set closes.

    The pad value mirrors the adjacent cell's magnitude (``|phi|``, always
    positive = outside), so where liquid touches a wall the interpolated
    surface lands exactly on the wall, half a cell beyond the last centre.
    """
    p = np.abs(np.pad(phi, 1, mode="edge")) + 1e-12
    inner = tuple(slice(1, -1) for _ in range(phi.ndim))
    p[inner] = phi
    return p


def _origin(origin, d: int) -> np.ndarray:
    o = np.zeros(3) if origin is None else np.asarray(list(origin) + [0.0] * (3 - len(origin)), np.float64)
    return o[:d]


def liquid_mesh_3d(phi: np.ndarray, dx: float, origin=None) -> tuple[np.ndarray, np.ndarray] | None:
    """Marching cubes (skimage) of the zero set of a cell-centred 3D level set.

    phi : (nx, ny, nz), negative inside the liquid, metres; dx : cell size, m;
    origin : world position (3,) of the grid's minimum corner, m (default 0).

    Returns (vertices (V, 3) float64 m, triangles (T, 3) int32), counter-clockwise
    seen from outside, closed at the domain walls (:func:`pad_closed`), or None
    when phi has no inside.
    """
    from skimage.measure import marching_cubes

    phi = np.asarray(phi, dtype=np.float64)
    if not np.any(phi < 0.0):
        return None
    padded = pad_closed(phi)
    try:
        # skimage's "descent" winding is counter-clockwise seen from the side with *lower* values,
        # i.e. outward for phi < 0 inside (checked in the tests: positive signed volume)
        verts, faces, _, _ = marching_cubes(padded, level=0.0, spacing=(dx, dx, dx), gradient_direction="descent")
    except (ValueError, RuntimeError):
        return None
    verts = verts - 0.5 * dx + _origin(origin, 3)  # padded index 1 is cell 0, whose centre is origin + dx/2
    return verts, faces.astype(np.int32)


def liquid_contours_2d(phi: np.ndarray, dx: float, origin=None) -> list[np.ndarray]:
    """The zero set of a cell-centred 2D level set as closed polylines (skimage.measure.find_contours).

    phi : (nx, ny) (or (nx, ny, 1)), negative inside, metres. Returns a list of (M, 2)
    float64 vertex arrays in metres, each closed (first vertex repeated last), the liquid
    on the left (counter-clockwise around liquid); [] when nothing is inside.
    """
    from skimage.measure import find_contours

    phi = np.asarray(phi, dtype=np.float64)
    if phi.ndim == 3 and phi.shape[2] == 1:
        phi = phi[:, :, 0]
    if not np.any(phi < 0.0):
        return []
    lines = find_contours(pad_closed(phi), 0.0)
    o = _origin(origin, 2)
    out = []
    for c in lines:
        # find_contours returns (row, col) = (i, j) index coordinates with the high values on the right
        # as seen in (x = i, y = j): the liquid (low values) is on the left, counter-clockwise around it
        out.append((c - 0.5) * dx + o)
    return out


def liquid_region_2d(phi: np.ndarray, dx: float) -> tuple[np.ndarray, np.ndarray] | None:
    """Triangulated region ``phi < 0`` of a cell-centred 2D level set.

    phi : (nx, ny), negative inside, metres; dx : cell size, metres.

    VTK's scalar clip (through pyvista) cuts the image of cell centres, padded by
    :func:`pad_closed`, to its ``phi < 0`` part with phi interpolated linearly along the
    edges (the filled counterpart of marching squares), and its triangulation splits the
    clipped quads. Returns (vertices (V, 3) metres at z = 0, triangles (T, 3) int32,
    counter-clockwise seen from +z), or None when nothing is inside.
    """
    import pyvista as pv

    phi = pad_closed(np.asarray(phi, dtype=np.float64))
    if not np.any(phi < 0):
        return None
    nx, ny = phi.shape
    # padded index 1 is cell 0 whose centre is 0.5 dx: the padded image starts at -0.5 dx
    image = pv.ImageData(dimensions=(nx, ny, 1), spacing=(dx, dx, 1.0), origin=(-0.5 * dx, -0.5 * dx, 0.0))
    image.point_data["phi"] = phi.ravel(order="F")           # VTK points run x fastest
    region = image.clip_scalar(scalars="phi", value=0.0, invert=True).triangulate()
    if region.n_cells == 0:
        return None
    tris = region.cells.reshape(-1, 4)[:, 1:].astype(np.int32)
    # a clipped edge from a pad cell to the next row's cell may cross zero past the wall (the pad mirrors
    # its own row's cell): clip to the domain
    xy = np.clip(np.asarray(region.points, dtype=np.float64)[:, :2], 0.0, (np.array(phi.shape) - 2) * dx)
    e1, e2 = xy[tris[:, 1]] - xy[tris[:, 0]], xy[tris[:, 2]] - xy[tris[:, 0]]
    cw = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0] < 0
    tris[cw] = tris[cw][:, [0, 2, 1]]
    return np.concatenate([xy, np.zeros((len(xy), 1))], 1), tris


def signed_volume(vertices: np.ndarray, triangles: np.ndarray) -> float:
    """Signed volume (m^3) enclosed by a triangle mesh; positive when the triangles are wound
    counter-clockwise seen from outside."""
    v = np.asarray(vertices, np.float64)[np.asarray(triangles)]
    return float(np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum() / 6.0)


def particle_phi(grid, x) -> np.ndarray:
    """The liquid's level set from particles as the renderer draws it: the particle level set of x
    ((N, d) m, numpy or torch) on ``grid`` redistanced 4 cells out (sim.levelset); grid.shape float32."""
    from sim.levelset import band_levelset

    x = torch.from_numpy(np.ascontiguousarray(x)) if isinstance(x, np.ndarray) else x
    return band_levelset(grid, x, 4).numpy()


def solid_mesh(model) -> tuple[np.ndarray, np.ndarray] | None:
    """Triangles of the scene's obstacles (not the walls) from their distance field, metres.

    3D: marching cubes of the obstacles' distance at cell centres ((V, 3), (T, 3));
    2D: two triangles per cell whose centre is inside an obstacle ((V, 2) at cell corners).
    None when the scene has no obstacle.
    """
    grid = model.grid
    c = grid.cell_centers(dtype=torch.float64).reshape(-1, grid.dim)
    sdf = model.solids.obstacles_sdf(c).view(grid.shape).numpy()
    if not np.isfinite(sdf).any() or sdf.min() >= 0:
        return None
    if grid.dim == 3:
        from skimage.measure import marching_cubes

        pad = np.pad(sdf, 1, constant_values=grid.dx)
        verts, faces, _, _ = marching_cubes(pad, 0.0)
        return (verts - 1 + 0.5) * grid.dx, faces.astype(np.int32)
    # 2D: two triangles per solid cell
    ij = np.argwhere(sdf < 0)
    corners = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=np.float64)
    verts = ((ij[:, None, :] + corners[None]) * grid.dx).reshape(-1, 2)
    base = np.arange(len(ij))[:, None] * 4
    faces = np.concatenate([base + [0, 1, 2], base + [0, 2, 3]]).astype(np.int32)
    return verts, faces
