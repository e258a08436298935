"""Export of sequences and level-set directories for other tools (``liquidctl export``).

Sources: a particle sequence (sim/sequence.py) or a level-set directory
(``liquidctl highres`` output). Formats:

* ``ply`` / ``obj``: one file per frame in the directory ``--out``, named
  with the frame's number (``points_NNNNNN.ply``, ``surface_NNNNNN.ply`` /
  ``surface_NNNNNN.obj``), plus the obstacles: static ones once (``solids.ply``
  / ``solids.obj``), moving ones per frame at that frame's pose
  (``solids_NNNNNN.ply`` / ``.obj``). Particles are binary little-endian PLY vertices with
  float ``x, y, z`` (m), ``vx, vy, vz`` (m/s) and ``id`` (int) when the
  sequence has ids; 2D sequences are written at z = 0. Surfaces: 3D, the
  triangle mesh of the liquid's zero set (liquidctl.surface; for a particle
  sequence from the particles' level set, for a level-set directory from
  its φ); 2D, the zero set's closed polylines (OBJ ``l`` elements, PLY
  ``edge`` elements). OBJ holds no particle attributes, so ``obj`` exports
  surfaces only.
* ``usd``: one stage (``.usd``, ``.usda`` or ``.usdc``, Pixar's usd-core),
  time code = frame number, ``timeCodesPerSecond`` = ``framesPerSecond`` =
  the sequence's fps, ``metersPerUnit`` = 1, ``upAxis`` = Y. Prims:
  ``/World/Liquid/Particles`` (UsdGeomPoints: time-sampled points,
  velocities (m/s), ids when present, extent; constant widths = the
  particle spacing dx / ppc^(1/d)), with ``surface`` ``/World/Liquid/Surface``
  (3D: a time-sampled UsdGeomMesh; 2D: time-sampled linear
  UsdGeomBasisCurves), and ``/World/Solids`` (a UsdGeomMesh of the
  obstacles: static, or time-sampled at each frame's pose when they move). A level-set directory has no particles: its stage holds the
  surface and the solids.

Every file is written atomically: per-frame files go to a marked partial
directory and are moved into ``--out`` once all are written; the stage is
saved to a temporary file renamed over the target.
"""
from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np

from sim.sequence import Sequence, SequenceError, atomic_file

from .errors import InputError
from .surface import liquid_contours_2d, liquid_mesh_3d, particle_phi, signed_volume, solid_mesh

FORMATS = ("usd", "ply", "obj")
USD_SUFFIXES = (".usd", ".usda", ".usdc")


# ------------------------------------------------------------------ sources
class ParticleSource:
    """A particle sequence: frames of x, v (N, d) float32 and optional id (N,) int64."""

    levelset = False

    def __init__(self, seq: Sequence):
        from .edit import sequence_model

        self.seq = seq
        self.path = seq.path
        self.scene, self.model = sequence_model(seq)
        self.grid = self.model.grid
        self.dim = self.grid.dim
        self.fps = float(seq.manifest["fps"])
        self.frames = seq.frames_written
        self.spacing = self.grid.dx / self.scene.particles_per_cell ** (1.0 / self.dim)

    def particles(self, i: int) -> dict:
        return self.seq.read_frame(i)

    def phi(self, i: int):
        """(φ cell grid float32 m, dx m, origin m) of frame i; φ is None when the frame has no particles."""
        x = self.particles(i)["x"]
        return (particle_phi(self.grid, x) if len(x) else None), self.grid.dx, None

    @property
    def moving(self) -> bool:
        return self.model.solids.moving

    def solids(self, i: int = 0):
        return solid_mesh(self.model.at(i / self.fps))


class LevelsetSource:
    """A level-set directory: φ per frame; solids from its guide's scene when the guide is there."""

    levelset = True

    def __init__(self, path, m: dict):
        from .highres import levelset_scene_model

        self.path, self.m = Path(path), m
        self.dim = len(m["grid_shape"])
        self.fps = float(m["fps"])
        self.frames = int(m["frames_written"])
        self.dx = float(m["dx"])
        self.origin = list(m.get("origin", [0.0] * self.dim))
        self.model = levelset_scene_model(m)

    def phi(self, i: int):
        from .highres import levelset_frame

        return levelset_frame(self.path, i, self.m), self.dx, self.origin

    @property
    def moving(self) -> bool:
        return self.model is not None and self.model.solids.moving

    def solids(self, i: int = 0):
        return None if self.model is None else solid_mesh(self.model.at(i / self.fps))


def open_source(path):
    from .highres import is_levelset_dir, open_levelset_dir

    if is_levelset_dir(path):
        return LevelsetSource(path, open_levelset_dir(path))
    return ParticleSource(Sequence.open(path))


def surface(src, i: int):
    """Frame i's liquid surface: 3D (vertices (V, 3) m, triangles (T, 3) int32) or None; 2D a list of
    closed (M, 2) polylines (m)."""
    phi, dx, origin = src.phi(i)
    if src.dim == 3:
        return None if phi is None else liquid_mesh_3d(phi, dx, origin)
    return [] if phi is None else liquid_contours_2d(phi, dx, origin)


#: an empty triangle mesh: a frame with no liquid, or no solid at a pose
NO_MESH = (np.zeros((0, 3)), np.zeros((0, 3), np.int32))


def outward_solids(src, i: int = 0):
    """The obstacles at frame i's pose as (V, 3) m vertices and outward-wound (T, 3) triangles, or None."""
    mesh = src.solids(i)
    if mesh is None:
        return None
    v, t = mesh
    v = as3(v)
    if src.dim == 3 and signed_volume(v, t) < 0:
        t = t[:, ::-1]
    return v, np.ascontiguousarray(t, np.int32)


def as3(x: np.ndarray) -> np.ndarray:
    """(N, 2) → (N, 3) with z = 0; (N, 3) unchanged."""
    x = np.asarray(x)
    return x if x.shape[1] == 3 else np.concatenate([x, np.zeros((len(x), 1), x.dtype)], 1)


def lines_to_arrays(lines: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Polylines → (vertices (V, 3) float64, counts (L,) int): the vertices of all lines, in order."""
    if not lines:
        return np.zeros((0, 3)), np.zeros(0, np.int64)
    return as3(np.concatenate(lines, 0)), np.array([len(c) for c in lines], np.int64)


# ------------------------------------------------------------------ PLY / OBJ
def ply_points_bytes(x: np.ndarray, v: np.ndarray | None = None, ids: np.ndarray | None = None) -> bytes:
    """Binary little-endian PLY of points: x (N, 2|3) (float32 kept exactly), v (N, 2|3) as vx, vy, vz,
    ids (N,) as int32 ``id``."""
    import io

    from plyfile import PlyData, PlyElement

    x = as3(np.asarray(x))
    fields = [("x", x.dtype), ("y", x.dtype), ("z", x.dtype)]
    cols = [x[:, 0], x[:, 1], x[:, 2]]
    if v is not None:
        v = as3(np.asarray(v))
        fields += [("vx", v.dtype), ("vy", v.dtype), ("vz", v.dtype)]
        cols += [v[:, 0], v[:, 1], v[:, 2]]
    if ids is not None:
        ids = np.asarray(ids)
        if len(ids) and (ids.min() < np.iinfo(np.int32).min or ids.max() > np.iinfo(np.int32).max):
            raise InputError("--format: ply: particle ids beyond the 32-bit range PLY holds; use --format usd")
        fields.append(("id", "i4"))
        cols.append(ids.astype(np.int32))
    rec = np.empty(len(x), dtype=fields)
    for (name, _), c in zip(fields, cols):
        rec[name] = c
    buf = io.BytesIO()
    PlyData([PlyElement.describe(rec, "vertex")], byte_order="<").write(buf)
    return buf.getvalue()


def ply_mesh_bytes(vertices: np.ndarray, triangles: np.ndarray | None = None,
                   edges: np.ndarray | None = None) -> bytes:
    """Binary PLY of a triangle mesh (float32 vertices; ``face`` with ``vertex_indices``) or of line
    segments (``edge`` with ``vertex1``, ``vertex2``)."""
    import io

    from plyfile import PlyData, PlyElement

    vertices = as3(np.asarray(vertices, np.float32))
    vert = np.empty(len(vertices), dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    vert["x"], vert["y"], vert["z"] = vertices.T
    els = [PlyElement.describe(vert, "vertex")]
    if triangles is not None:
        face = np.empty(len(triangles), dtype=[("vertex_indices", "i4", (3,))])
        face["vertex_indices"] = triangles
        els.append(PlyElement.describe(face, "face"))
    if edges is not None:
        e = np.empty(len(edges), dtype=[("vertex1", "i4"), ("vertex2", "i4")])
        e["vertex1"], e["vertex2"] = np.asarray(edges).T
        els.append(PlyElement.describe(e, "edge"))
    buf = io.BytesIO()
    PlyData(els, byte_order="<").write(buf)
    return buf.getvalue()


def obj_bytes(vertices: np.ndarray, triangles: np.ndarray | None = None, counts: np.ndarray | None = None) -> bytes:
    """Wavefront OBJ text: ``v`` lines (float32 printed with 9 significant digits, which reads back to
    the same float32), then ``f`` triangles or ``l`` polylines (``counts`` vertices each), 1-based."""
    v = as3(np.asarray(vertices, np.float32))
    parts = ["# liquidctl export\n"]
    parts += [f"v {a:.9g} {b:.9g} {c:.9g}\n" for a, b, c in v.tolist()]
    if triangles is not None:
        parts += [f"f {a} {b} {c}\n" for a, b, c in (np.asarray(triangles) + 1).tolist()]
    if counts is not None:
        start = 1
        for n in np.asarray(counts).tolist():
            parts.append("l " + " ".join(map(str, range(start, start + n))) + "\n")
            start += n
    return "".join(parts).encode()


def line_edges(counts: np.ndarray) -> np.ndarray:
    """(E, 2) vertex-index pairs joining consecutive vertices within each polyline."""
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    idx = [np.stack([s + np.arange(n - 1), s + np.arange(1, n)], 1) for s, n in zip(starts, counts) if n > 1]
    return np.concatenate(idx, 0) if idx else np.zeros((0, 2), np.int64)


def surface_bytes(fmt: str, dim: int, surf) -> bytes:
    if dim == 3:
        v, t = surf if surf is not None else NO_MESH
        return ply_mesh_bytes(v, triangles=t) if fmt == "ply" else obj_bytes(v, triangles=t)
    v, counts = lines_to_arrays(surf)
    return ply_mesh_bytes(v, edges=line_edges(counts)) if fmt == "ply" else obj_bytes(v, counts=counts)


def export_files(src, fmt: str, out: Path, frames: range, with_surface: bool, progress=None) -> list[str]:
    """ply/obj: the per-frame files (module docstring) into the directory ``out``; returns their names."""
    from .outputs import make_partial

    out = Path(out)
    points = not src.levelset and fmt == "ply"
    with_surface = with_surface or src.levelset or fmt == "obj"
    tmp = make_partial(out)
    names = []
    try:
        def write_solids(name, solids):
            if solids is not None:
                (tmp / name).write_bytes(ply_mesh_bytes(*solids) if fmt == "ply" else obj_bytes(*solids))
                names.append(name)

        if not src.moving:
            write_solids(f"solids.{fmt}", outward_solids(src))
        for i in frames:
            if src.moving:
                write_solids(f"solids_{i:06d}.{fmt}", outward_solids(src, i))
            if points:
                f = src.particles(i)
                name = f"points_{i:06d}.ply"
                (tmp / name).write_bytes(ply_points_bytes(f["x"], f["v"], f.get("id")))
                names.append(name)
            if with_surface:
                name = f"surface_{i:06d}.{fmt}"
                (tmp / name).write_bytes(surface_bytes(fmt, src.dim, surface(src, i)))
                names.append(name)
            if progress:
                progress(i)
        out.mkdir(parents=True, exist_ok=True)
        for name in names:
            with open(tmp / name, "rb") as fh:      # on disk before it is published
                os.fsync(fh.fileno())
            os.replace(tmp / name, out / name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return names


# ------------------------------------------------------------------ USD
def _mesh_arrays(v: np.ndarray, t: np.ndarray):
    from pxr import Vt

    return (Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(as3(v), np.float32)),
            Vt.IntArray.FromNumpy(np.full(len(t), 3, np.int32)),
            Vt.IntArray.FromNumpy(np.ascontiguousarray(t, np.int32).reshape(-1)))


def _extent(v: np.ndarray, pad: float = 0.0):
    from pxr import Gf, Vt

    if len(v) == 0:
        return Vt.Vec3fArray([Gf.Vec3f(0, 0, 0), Gf.Vec3f(0, 0, 0)])
    lo, hi = v.min(0) - pad, v.max(0) + pad
    return Vt.Vec3fArray([Gf.Vec3f(*map(float, lo)), Gf.Vec3f(*map(float, hi))])


def _set_mesh(mesh, v: np.ndarray, tri: np.ndarray, t=None) -> None:
    """A UsdGeomMesh's points, faces and extent: at time code t, or as default values (t None)."""
    from pxr import Usd

    at = Usd.TimeCode.Default() if t is None else t
    p, c, idx = _mesh_arrays(v, tri)
    mesh.CreatePointsAttr().Set(p, at)
    mesh.CreateFaceVertexCountsAttr().Set(c, at)
    mesh.CreateFaceVertexIndicesAttr().Set(idx, at)
    mesh.CreateExtentAttr().Set(_extent(as3(v)), at)


def build_stage(src, path: str, frames: range, with_surface: bool, progress=None):
    """Author the stage (module docstring) into a new layer at ``path`` and save it."""
    from pxr import Usd, UsdGeom, Vt

    stage = Usd.Stage.CreateNew(path)
    stage.SetMetadata("comment", f"liquidctl export of {src.path}")
    stage.SetTimeCodesPerSecond(src.fps)
    stage.SetFramesPerSecond(src.fps)
    stage.SetStartTimeCode(frames[0])
    stage.SetEndTimeCode(frames[-1])
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    world = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(world.GetPrim())
    UsdGeom.Scope.Define(stage, "/World/Liquid")
    pts = None
    if not src.levelset:
        pts = UsdGeom.Points.Define(stage, "/World/Liquid/Particles")
        pts.CreateWidthsAttr(Vt.FloatArray([float(src.spacing)]))
        pts.SetWidthsInterpolation(UsdGeom.Tokens.constant)
        pts.CreateDisplayColorAttr([(0.10, 0.42, 0.85)])
    surf = None
    if with_surface or src.levelset:
        if src.dim == 3:
            surf = UsdGeom.Mesh.Define(stage, "/World/Liquid/Surface")
            surf.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        else:
            surf = UsdGeom.BasisCurves.Define(stage, "/World/Liquid/Surface")
            surf.CreateTypeAttr(UsdGeom.Tokens.linear)
            surf.CreateWrapAttr(UsdGeom.Tokens.nonperiodic)
        surf.CreateDisplayColorAttr([(0.10, 0.42, 0.85)])
    solids = outward_solids(src, frames[0])
    mesh = None
    if solids is not None or src.moving:
        mesh = UsdGeom.Mesh.Define(stage, "/World/Solids")
        mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        mesh.CreateDisplayColorAttr([(0.62, 0.62, 0.60)])
        if not src.moving:
            _set_mesh(mesh, *solids)
    for i in frames:
        t = float(i)
        if mesh is not None and src.moving:          # its own topology per pose: marching cubes of the posed body
            posed = outward_solids(src, i)
            _set_mesh(mesh, *(posed if posed is not None else NO_MESH), t)
        if pts is not None:
            f = src.particles(i)
            x = np.ascontiguousarray(as3(f["x"]), np.float32)
            pts.CreatePointsAttr().Set(Vt.Vec3fArray.FromNumpy(x), t)
            pts.CreateVelocitiesAttr().Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(as3(f["v"]), np.float32)), t)
            if f.get("id") is not None:
                pts.CreateIdsAttr().Set(Vt.Int64Array.FromNumpy(np.ascontiguousarray(f["id"], np.int64)), t)
            pts.CreateExtentAttr().Set(_extent(x, 0.5 * src.spacing), t)
        if surf is not None:
            s = surface(src, i)
            if src.dim == 3:
                _set_mesh(surf, *(s if s is not None else NO_MESH), t)
            else:
                v, counts = lines_to_arrays(s)
                surf.CreatePointsAttr().Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(v, np.float32)), t)
                surf.CreateCurveVertexCountsAttr().Set(Vt.IntArray.FromNumpy(counts.astype(np.int32)), t)
                surf.CreateExtentAttr().Set(_extent(v), t)
        if progress:
            progress(i)
    stage.GetRootLayer().Save()


def export_usd(src, out: Path, frames: range, with_surface: bool, progress=None) -> Path:
    """usd: the whole stage written to a temporary file next to ``out`` and renamed over it."""
    out = Path(out)
    with atomic_file(out, f".tmp{out.suffix}") as tmp:
        os.unlink(tmp)                              # USD creates its layer itself and refuses an existing file
        build_stage(src, tmp, frames, with_surface, progress)
    return out


def check_format(fmt: str, out: Path, src, with_surface: bool) -> None:
    """Refuse a format / --out / --surface combination that cannot be written (InputError)."""
    if fmt not in FORMATS:
        raise InputError(f"--format: unknown format {fmt!r}; use one of {', '.join(FORMATS)}")
    if fmt == "usd":
        if out.suffix.lower() not in USD_SUFFIXES:
            raise InputError(f"--out: {out}: a USD stage needs a file name ending in {', '.join(USD_SUFFIXES)}")
    elif out.suffix.lower() in USD_SUFFIXES + (".ply", ".obj"):
        raise InputError(f"--out: {out}: {fmt} writes one file per frame; give a directory")
    if src.frames == 0:
        raise SequenceError(src.path, "frames", "the sequence has no frames")
