"""Mesh patches as controls (§4 Remark after eq. 2, and the Remark after eq. 9).

A patch is a small triangle mesh (OBJ, PLY or STL) the liquid surface should
take the shape of. Its vertices become the control particles L of eq. 2 and
its one-ring cotangent weights [Meyer et al. 2002] replace the uniform
1/|N| weights of the Laplacian regulariser E_lap (eq. 9).

Loading: pymeshlab reads the file; the mesh is moved into the world by the
4×4 ``transform`` (world = T @ [v, 1]) and cleaned (duplicate vertices
merged, duplicate and zero-area faces removed, non-manifold edges repaired
by dropping the faces that stick out of the surface there (fins), then
pymeshlab's non-manifold edge and vertex repair, unreferenced vertices
dropped), then remeshed isotropically to edge length ≈ h — after the
transform, so the control points are about one cell apart in the world
whatever the transform's scale.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from .controls import Control
from .errors import PatchError

__all__ = ["FORMATS", "PatchError", "cotan_laplacian", "load_patch", "patch_control", "read_mesh"]

FORMATS = (".obj", ".ply", ".stl")


def _transform(path, transform) -> np.ndarray:
    T = np.eye(4) if transform is None else np.asarray(transform, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise PatchError(path, f"transform must be a finite 4x4 matrix, got shape {T.shape}")
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0]):
        raise PatchError(path, f"transform must be affine (last row 0 0 0 1), got {T[3].tolist()}")
    if abs(np.linalg.det(T[:3, :3])) < 1e-12:
        raise PatchError(path, "transform is singular (it flattens the patch)")
    return T


def _drop_fins(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Faces F (F, 3) with non-manifold edges repaired: of the k > 2 faces on such an edge, the two
    most nearly coplanar (largest |n_a · n_b|) stay and the others — fins sticking out of the
    surface — go. (pymeshlab's own repair drops faces in file order, which can punch a hole in the
    surface and keep the fin.)"""
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    e = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    face = np.tile(np.arange(len(F)), 3)
    _, inv, count = np.unique(e, axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    drop = np.zeros(len(F), dtype=bool)
    for edge in np.nonzero(count > 2)[0]:
        fs = face[inv == edge]
        fs = fs[~drop[fs]]
        if len(fs) <= 2:
            continue
        c = np.abs(n[fs] @ n[fs].T) - 2 * np.eye(len(fs))
        a, b = np.unravel_index(np.argmax(c), c.shape)
        drop[np.setdiff1d(fs, fs[[a, b]])] = True
    return F[~drop]


def _reason(e: Exception) -> str:
    """pymeshlab's message on one line, without the file name it repeats."""
    msg = " ".join(str(e).split())
    if "Error details:" in msg:
        msg = msg.split("Error details:", 1)[1].strip()
    return msg or type(e).__name__


def _check_stl(path: Path) -> None:
    """A binary STL must be 84 + 50·n bytes for the n triangles its header counts (a corrupt count
    makes the reader allocate or loop for ever); an ASCII one starts with ``solid``."""
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(84)
    if head[:5].lower() == b"solid" and b"facet" in path.read_bytes()[:4096].lower():
        return
    if len(head) < 84:
        raise PatchError(path, f"cannot read it as a mesh (not an STL file: {size} bytes, shorter than a binary "
                         f"STL header)")
    n = int.from_bytes(head[80:84], "little")
    if size != 84 + 50 * n:
        raise PatchError(path, f"cannot read it as a mesh (corrupt binary STL: its header counts {n} triangles, "
                         f"{84 + 50 * n} bytes, the file has {size})")


def _open(path: Path):
    """A pymeshlab MeshSet holding the file's mesh, after the checks every patch file gets."""
    import pymeshlab

    if path.suffix.lower() not in FORMATS:
        raise PatchError(path, f"unsupported mesh format {path.suffix or '(none)'}; use {', '.join(FORMATS)}")
    if not path.is_file():
        raise PatchError(path, "no such file")
    if path.stat().st_size == 0:
        raise PatchError(path, "the file is empty")
    if path.suffix.lower() == ".stl":
        _check_stl(path)
    ms = pymeshlab.MeshSet()
    try:
        ms.load_new_mesh(str(path))
    except Exception as e:                     # pymeshlab.PyMeshLabException and friends
        raise PatchError(path, f"cannot read it as a mesh ({_reason(e)})") from None
    m = ms.current_mesh()
    if m.vertex_number() == 0:
        raise PatchError(path, "contains no vertices (not a mesh file?)")
    if m.face_number() == 0:
        raise PatchError(path, f"has {m.vertex_number()} vertices but no faces (a point cloud?); a patch needs triangles")
    if not np.isfinite(m.vertex_matrix()).all():
        raise PatchError(path, "has non-finite vertex coordinates")
    return ms


def read_mesh(path) -> tuple[np.ndarray, np.ndarray]:
    """The patch file as it is (no clean-up, no transform), for drawing it while it is placed:
    (vertices (V, 3) float64, faces (F, 3) int64). Raises :class:`PatchError` as :func:`load_patch` does."""
    ms = _open(Path(path))                      # the MeshSet owns the mesh: keep it alive while reading
    m = ms.current_mesh()
    return np.asarray(m.vertex_matrix(), dtype=np.float64).copy(), np.asarray(m.face_matrix(), dtype=np.int64).copy()


def load_patch(path, transform=None, h: float = 1.0, iterations: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """Load, clean, place and remesh a patch: (vertices (V, 3) float64 metres, faces (F, 3) int64).

    ``transform``: 4×4 affine, world = T @ [v, 1] (None = identity); ``h``: target edge
    length (metres, the grid spacing); ``iterations``: isotropic remeshing passes.
    Raises :class:`PatchError` for a missing, empty or unreadable file, or one without faces.
    """
    import pymeshlab

    path = Path(path)
    T = _transform(path, transform)
    if not h > 0:
        raise ValueError(f"h must be positive, got {h}")
    ms = _open(path)
    try:
        ms.set_matrix(transformmatrix=T)                 # into the world first: the fin test looks at angles there
        ms.meshing_remove_duplicate_vertices()
        ms.meshing_remove_duplicate_faces()
        ms.meshing_remove_null_faces()
        ms.meshing_remove_unreferenced_vertices()
        m = ms.current_mesh()
        V, F = m.vertex_matrix(), m.face_matrix()
        kept = _drop_fins(V, F)
        if len(kept) < len(F):
            ms.add_mesh(pymeshlab.Mesh(vertex_matrix=V, face_matrix=kept), "patch")
            ms.meshing_remove_unreferenced_vertices()
        ms.meshing_repair_non_manifold_edges()          # whatever _drop_fins left
        ms.meshing_repair_non_manifold_vertices()
        ms.meshing_remove_unreferenced_vertices()
        if ms.current_mesh().face_number() == 0:
            raise PatchError(path, "no faces left after removing degenerate and duplicate ones")
        ms.meshing_isotropic_explicit_remeshing(targetlen=pymeshlab.PureValue(float(h)), iterations=int(iterations))
        ms.meshing_remove_unreferenced_vertices()
    except PatchError:
        raise
    except Exception as e:
        raise PatchError(path, f"cleaning or remeshing failed ({_reason(e)})") from None
    m = ms.current_mesh()
    V = np.asarray(m.vertex_matrix(), dtype=np.float64).copy()
    F = np.asarray(m.face_matrix(), dtype=np.int64).copy()
    if len(F) == 0 or not np.isfinite(V).all():
        raise PatchError(path, "remeshing left no usable triangles")
    return V, F


def cotan_laplacian(vertices, faces) -> torch.Tensor:
    """Sparse (V, V) float64: (Lδ)_i = Σ_{j∈N(i)} w_ij (δ_j − δ_i), one-ring cotangent weights.

    w_ij ∝ (cot α_ij + cot β_ij)/2, α, β the angles opposite edge ij (one angle on a
    boundary edge) [Meyer et al. 2002], normalised per row to sum to 1 (the mixed
    area of Meyer et al. cancels then; cf. :func:`liquidctl.controls.neighbour_laplacian`).
    Negative edge weights (obtuse pairs) are clipped to 0; a vertex whose weights
    all vanish falls back to uniform 1/|N| weights; an isolated vertex gets a zero row.
    """
    V = np.asarray(vertices.detach().cpu().numpy() if isinstance(vertices, torch.Tensor) else vertices, dtype=np.float64)
    F = np.asarray(faces.detach().cpu().numpy() if isinstance(faces, torch.Tensor) else faces, dtype=np.int64)
    n = V.shape[0]
    if F.size == 0:
        return torch.sparse_coo_tensor(torch.zeros(2, 0, dtype=torch.long), torch.zeros(0, dtype=torch.float64), (n, n),
                                       check_invariants=True).coalesce()
    if F.ndim != 2 or F.shape[1] != 3 or F.min() < 0 or F.max() >= n:
        raise ValueError(f"faces must be (F, 3) indices into {n} vertices")
    rows, cols, vals = [], [], []
    for k in range(3):                       # the angle at corner k is opposite edge (i, j)
        i, j, c = F[:, (k + 1) % 3], F[:, (k + 2) % 3], F[:, k]
        a, b = V[i] - V[c], V[j] - V[c]
        cross = np.linalg.norm(np.cross(a, b), axis=1)
        dot = (a * b).sum(1)
        cot = np.where(cross > 1e-12 * (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1) + 1e-300),
                       dot / np.maximum(cross, 1e-300), 0.0)
        rows += [i, j]
        cols += [j, i]
        vals += [0.5 * cot, 0.5 * cot]
    r, c, w = np.concatenate(rows), np.concatenate(cols), np.concatenate(vals)
    keep = r != c
    r, c, w = r[keep], c[keep], w[keep]
    # sum both sides of each edge: unique (r, c) pairs
    key = r * n + c
    uk, inv = np.unique(key, return_inverse=True)
    w = np.bincount(inv, weights=w, minlength=len(uk))
    r, c = uk // n, uk % n
    w = np.clip(w, 0.0, None)
    deg = np.bincount(r, minlength=n).astype(np.float64)
    s = np.bincount(r, weights=w, minlength=n)
    uniform = (s <= 1e-12 * np.maximum(deg, 1))[r]
    w = np.where(uniform, 1.0 / np.maximum(deg[r], 1), w / np.maximum(s[r], 1e-300))
    has = deg > 0
    diag = np.nonzero(has)[0]
    idx = np.concatenate([np.stack([r, c]), np.stack([diag, diag])], axis=1)
    val = np.concatenate([w, -np.ones(len(diag))])
    return torch.sparse_coo_tensor(torch.as_tensor(idx), torch.as_tensor(val), (n, n),
                                   check_invariants=True).coalesce()


def patch_control(vertices_m, faces, h: float, target: str = "free_surface") -> Control:
    """A ``patch`` :class:`Control`: points = vertices / h (cells), laplacian = :func:`cotan_laplacian`."""
    V = torch.as_tensor(np.asarray(vertices_m, dtype=np.float64)) / h
    if V.ndim != 2 or V.shape[1] != 3 or V.shape[0] == 0:
        raise ValueError(f"vertices must be (V, 3), got {tuple(V.shape)}")
    return Control("patch", V, target=target, laplacian=cotan_laplacian(V, faces))
