"""Guided high-resolution simulation writing EXR level-set volumes (``liquidctl highres``).

The final shot of the workflow: the low-resolution sequence an animator has
edited (the *guide*, spacing h = dx_c) is re-simulated with FLIP on a grid
S times finer (spacing dx_f = h / S, same domain and solids), and each
frame's liquid is written as a signed-distance volume (``liquidctl.exr``).

Method (after Nielsen & Bridson 2011, "Guide shapes for high resolution
naturalistic liquid simulation"). Their observation: the large-scale
motion of a liquid lives in its bulk and is fixed by the low-resolution
simulation; what a finer grid adds — ripples, thin sheets, splashes — lives
in a thin outer shell of liquid. They compute a *guide shape* from the
coarse liquid (its surface pulled inward) and solve the fine simulation only
in the shell around it, the guide shape acting as a boundary that moves with
the coarse velocity. Here the fine solve covers the whole liquid instead
(the solver, sim/flip.py, is not forked: guidance is one force hook), and the
guide shape is enforced softly, by an exponential relaxation per sub-step
in the region deeper than a band under the guide's surface; the shell (the
band) moves freely. What is relaxed is only the fine velocity's low-pass
part, so detail finer than the guide's grid survives even in the bulk (the
filtered matching of Nielsen, Christensen, Zafar, Roble & Museth 2009,
"Guiding of smoke animations through variational coupling of simulations at
different resolutions"). Being a full fine solve, it costs what an unguided
fine run costs plus the guide's fields (bench/highres_bench.py), not less as
the shell-only solve would.

* **Seeding.** The fine run starts from the scene's own initial liquid
  seeded at the fine spacing (``seed_particles`` of the scene at dx_f,
  ``particles_per_cell`` per fine cell) — the same shapes the guide's frame
  0 was seeded from, sampled afresh rather than copied from the guide's
  coarser particles.
* **Guide fields.** For guide frame j (particles xʲ, vʲ): the guide's grid
  velocity Ūʲ = P2G(xʲ, vʲ) on the coarse MAC grid, extrapolated 2 faces
  and held to the walls, upsampled to the fine faces by multilinear
  interpolation; and the guide's signed distance φ̄ʲ = redistance(particle
  level set of xʲ), sampled at the fine faces. Between frames both are
  interpolated linearly in time: at t = (j + s)/fps, Ū(t) = (1−s)Ūʲ + sŪʲ⁺¹.
* **Bulk weight.** w(x) = smoothstep((−φ̄(x) − B·h) / h) clamped to [0, 1]:
  0 outside the guide and within the band of B coarse cells under its
  surface, 1 deeper than (B + 1) coarse cells.
* **Low-pass filter.** L(u) restricts a fine face field to the coarse faces
  (the fine faces on each coarse face's plane, averaged over its S^(d−1)
  sub-faces) and interpolates it back to the fine faces. Only L(u) is
  pulled toward the guide: the force is proportional to the low-pass
  mismatch Ū − L(u), so a fine-scale component of u that L averages away
  draws no force (in the fully guided bulk, where w = 1, the increment is
  itself smooth and leaves u − L(u) as it was).
* **Force.** With u the grid velocity transferred from the particles at the
  sub-step's start and g the gravity the solver adds in the same sub-step,
  the increment on each face is

      Δu = w · (1 − e^(−C·dt)) · (Ū(t + dt) − L(u) − g·dt),

  i.e. after gravity the low-pass part of the velocity relaxes toward the
  guide's at rate C (s⁻¹): it moves by the fraction 1 − e^(−C·dt) per
  sub-step, the same per unit time whatever the sub-step (the fine grid's
  CFL steps are S times shorter). The pressure projection follows, so the
  result stays divergence-free; where w = 0 the fine liquid moves freely.

Output (docs/formats.md, "Level-set directory"): ``DIR/manifest.json``
(format ``liquidctl-levelset``), ``DIR/levelset/NNNNNN.exr`` per frame (φ of
the fine particles at fine cell centres: the quadratic particle level set,
redistanced over the whole grid), and ``DIR/checkpoint.npz`` (the fine
particles of the last written frame) from which ``resume`` continues; every
file is written atomically, so a resumed run writes the same bytes as an
uninterrupted one (on the same device with the same number of torch threads:
the solver's parallel float reductions are ordered by the thread count).
"""
from __future__ import annotations

import json
import math
import time
import zipfile
from pathlib import Path

import numpy as np
import torch

from sim.extrapolate import extrapolate_faces
from sim.flip import Model, State, advance_to, apply_boundaries
from sim.grid import Grid
from sim.levelset import particle_levelset, redistance, volume
from sim.scene import Scene, SceneError, parse_scene, seed_particles
from sim.limits import machine_memory
from sim.sequence import Sequence, SequenceError, atomic_write_bytes, atomic_write_json, npz_bytes
from sim.transfer import face_offset, g2p, interpolate, p2g
from sim.window import Window

from .exr import ExrError, read_levelset, write_levelset
from .guided import central_gradient

FORMAT = "liquidctl-levelset"
VERSION = 1
DEFAULT_BAND = 2.0        # coarse cells of free layer under the guide's surface
DEFAULT_STRENGTH = 30.0   # s⁻¹: at 30 fps the bulk's low-pass velocity closes 63 % of its gap to the guide a frame


class HighresError(SequenceError):
    """Bad input to a high-res run: ``path`` (file or option), ``fieldname`` and what is wrong."""


def levelset_name(i: int) -> str:
    return f"{i:06d}.exr"


# ----------------------------------------------------------------- input checks
def parse_scale(text) -> int:
    """``--scale`` → an integer ≥ 2 (HighresError otherwise)."""
    try:
        value = float(text)
    except (TypeError, ValueError):
        raise HighresError("--scale", "scale", f"must be an integer >= 2, got {text!r}") from None
    if not math.isfinite(value) or value != int(value) or value < 2:
        raise HighresError("--scale", "scale", f"must be an integer >= 2, got {text!r}")
    return int(value)


def guide_scene(seq: Sequence) -> Scene:
    mpath = seq.path / "manifest.json"
    try:
        scene = parse_scene(seq.manifest["scene"], str(mpath))
    except SceneError as e:
        raise HighresError(mpath, "scene", f"{e.fieldname}: {e.message}") from None
    if list(scene.shape) != list(seq.manifest["grid_shape"]):
        raise HighresError(mpath, "grid_shape", "does not match its scene")
    return scene


def fine_scene(scene: Scene, scale: int) -> Scene:
    """The scene at spacing dx / scale: same domain, liquid, solids and parameters; grid scale × finer."""
    raw = dict(scene.raw)
    raw.pop("resolution", None)
    raw["dx"] = scene.dx / scale
    fine = parse_scene(raw, scene.name)
    if list(fine.shape) != [scale * n for n in scene.shape]:
        raise HighresError("--scale", "scale", f"the fine grid {fine.shape} is not {scale} x the guide's {scene.shape}")
    return fine


def estimate_bytes(coarse_particles: int, coarse_shape, scale: int) -> int:
    """Memory (bytes) a run at ``scale`` needs, estimated before anything is allocated.

    Particles: x, v and a dozen (N, d) float32 temporaries of the step (48·d
    bytes), the d face stencils of P2G (2^d int32 indices + float32 weights
    each) and the level set's 3^d-point stencil. Cells: ~64 float32 fields
    (face velocities, their FLIP copies, two guide frames of velocity and
    distance, pressure solve and multigrid hierarchy).
    """
    d = len(coarse_shape)
    n = coarse_particles * scale ** d
    cells = math.prod(coarse_shape) * scale ** d
    per_particle = 48 * d + d * 2 ** d * 8 + 3 ** d * 8
    return int(n * per_particle + cells * 64 * 4)


def available_bytes(device: str) -> int:
    dev = torch.device(device)
    if dev.type == "cuda":
        return int(torch.cuda.get_device_properties(dev).total_memory)
    return machine_memory()


# ------------------------------------------------------------------ the guide
def smoothstep(s: torch.Tensor) -> torch.Tensor:
    s = s.clamp(0.0, 1.0)
    return s * s * (3 - 2 * s)


class Guide:
    """The guide sequence's fields on the fine grid, per frame and interpolated in time.

    ``velocity(j)`` / ``distance(j)``: lists of d fine face tensors (m/s; m),
    ``frame_fields(t)`` blends frames linearly at time t (s). Frames are
    computed on demand and the last few kept (a run walks forward in time).
    """

    def __init__(self, seq: Sequence, coarse: Model, fine: Model, scale: int):
        self.seq, self.coarse, self.fine, self.scale = seq, coarse, fine, scale
        self.fps = float(seq.manifest["fps"])
        self.frames = seq.frames_written
        dev, dt = fine.device, fine.dtype
        self.face_points = [fine.grid.face_centers(a, dev, dt).reshape(-1, fine.grid.dim) for a in range(fine.grid.dim)]
        self.cell_points = fine.grid.cell_centers(dev, dt).reshape(-1, fine.grid.dim)
        self._cache: dict[int, tuple] = {}
        self._window_points = (None, None)          # a window's fine face centres (upsample_faces)

    def _particles(self, j: int):
        f = self.seq.read_frame(j)
        dev, dt = self.fine.device, self.fine.dtype
        return (torch.from_numpy(np.ascontiguousarray(f["x"])).to(dev, dt),
                torch.from_numpy(np.ascontiguousarray(f["v"])).to(dev, dt))

    def coarse_distance(self, x: torch.Tensor) -> torch.Tensor:
        """Signed distance of guide particles x (N, d) on the coarse grid (coarse shape, metres)."""
        g = self.coarse.grid
        return redistance(particle_levelset(g, x, kernel="quadratic"), g.dx)

    def upsample_faces(self, u: list[torch.Tensor], window: Window | None = None) -> list[torch.Tensor]:
        """Coarse face field → fine face field by multilinear interpolation. ``window``: u is the coarse
        faces of a fine window aligned to the scale (:meth:`lowpass`), the result that window's faces."""
        g, d = self.coarse.grid, self.coarse.grid.dim
        if window is None:
            return [interpolate(ua, self.face_points[a], g.dx, face_offset(d, a)).view(self.fine.grid.face_shape(a))
                    for a, ua in enumerate(u)]
        if self._window_points[0] != window:
            fg, dev, dt = self.fine.grid, self.fine.device, self.fine.dtype
            pts = [fg._lattice(window.local.face_shape(a), face_offset(d, a, window.lo), dev, dt).reshape(-1, d)
                   for a in range(d)]
            self._window_points = (window, pts)
        coarse_lo = [lo // self.scale for lo in window.lo]
        return [interpolate(ua, self._window_points[1][a], g.dx, face_offset(d, a, coarse_lo))
                .view(window.local.face_shape(a)) for a, ua in enumerate(u)]

    def upsample_cells(self, phi: torch.Tensor) -> torch.Tensor:
        g = self.coarse.grid
        return interpolate(phi, self.cell_points, g.dx, [0.5] * g.dim).view(self.fine.grid.shape)

    def frame(self, j: int):
        """(Ūʲ fine faces m/s, φ̄ʲ at fine faces m) for guide frame j."""
        if j not in self._cache:
            x, v = self._particles(j)
            g, d = self.coarse.grid, self.coarse.grid.dim
            u, wsum = p2g(g, x, v)
            u = apply_boundaries(self.coarse, extrapolate_faces(u, [w > 0 for w in wsum], 2, in_place=True))
            phi = self.coarse_distance(x)
            phi_faces = [interpolate(phi, self.face_points[a], g.dx, [0.5] * d).view(self.fine.grid.face_shape(a))
                         for a in range(d)]
            if len(self._cache) >= 3:
                self._cache.pop(min(self._cache))
            self._cache[j] = (self.upsample_faces(u), phi_faces)
        return self._cache[j]

    def fields_at(self, t: float, window: Window | None = None):
        """Guide velocity and distance on fine faces at time t (s), linear in time between frames; on
        ``window``'s faces alone if given."""
        f = min(max(t * self.fps, 0.0), self.frames - 1.0)
        j = min(int(math.floor(f)), max(self.frames - 2, 0))
        s = f - j
        crop = window.crop_faces if window is not None else (lambda fields: fields)
        u0, p0 = (crop(x) for x in self.frame(j))
        if s <= 0 or self.frames == 1:
            return u0, p0
        u1, p1 = (crop(x) for x in self.frame(j + 1))
        return ([a + s * (b - a) for a, b in zip(u0, u1)], [a + s * (b - a) for a, b in zip(p0, p1)])

    def lowpass(self, u: list[torch.Tensor], window: Window | None = None) -> list[torch.Tensor]:
        """L(u): fine face field → mean over each coarse face's fine sub-faces → interpolated back to fine faces.
        ``window``: u is that window's faces (its bounds multiples of the scale), and so is L(u); within
        the scale's reach of its edge L(u) reads the window's last coarse faces (the sub-step uses
        nothing there: sim/window.py)."""
        S, d = self.scale, self.fine.grid.dim
        pool = torch.nn.functional.avg_pool2d if d == 2 else torch.nn.functional.avg_pool3d
        coarse = []
        for a, ua in enumerate(u):
            # the fine faces on the coarse faces' planes (every S-th along a), then the mean of each S^(d-1) block
            on_planes = ua.index_select(a, torch.arange(0, ua.shape[a], S, device=ua.device))
            kernel = tuple(1 if b == a else S for b in range(d))
            coarse.append(pool(on_planes[None, None], kernel, stride=kernel)[0, 0])
        return self.upsample_faces(coarse, window)


class GuideForce:
    """Force hook (sim/flip.py ``Force``): Δu = w·(1 − e^(−C·dt))·(Ū(t + dt) − L(u) − g·dt) on fine faces.

    ``band`` B in coarse cells, ``strength`` C in s⁻¹ (see the module docstring).
    """

    #: sim.flip.step may run the sub-step on a window whose bounds are multiples of the scale
    takes_window = True

    def __init__(self, guide: Guide, band: float = DEFAULT_BAND, strength: float = DEFAULT_STRENGTH):
        self.guide, self.band, self.strength = guide, float(band), float(strength)
        self.window_align = guide.scale

    def weight(self, phi_faces: list[torch.Tensor]) -> list[torch.Tensor]:
        h = self.guide.coarse.grid.dx
        return [smoothstep((-p - self.band * h) / h) for p in phi_faces]

    def __call__(self, state: State, model: Model, u, dt: float, window: Window | None = None):
        target, phi = self.guide.fields_at(state.t + dt, window)
        low = self.guide.lowpass(u, window)
        rate = 1.0 - math.exp(-self.strength * dt)
        g = model.params.gravity
        return [w * rate * (ta - la - g[a] * dt) for a, (w, ta, la) in enumerate(zip(self.weight(phi), target, low))]


# -------------------------------------------------------------- measurements
def _interface_points(phi: torch.Tensor, dx: float) -> torch.Tensor:
    """(M, d) points on the zero set of a distance field: the cells next to a sign change, each moved
    along −φ∇φ/|∇φ| onto the interface (closest-point projection)."""
    d = phi.dim()
    cross = torch.zeros_like(phi, dtype=torch.bool)
    for a in range(d):
        n = phi.shape[a]
        lo, hi = phi.narrow(a, 0, n - 1), phi.narrow(a, 1, n - 1)
        ch = (lo < 0) != (hi < 0)
        cross.narrow(a, 0, n - 1).logical_or_(ch)
        cross.narrow(a, 1, n - 1).logical_or_(ch)
    grad = central_gradient(phi, dx)
    n = grad / grad.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    centers = Grid(tuple(phi.shape), dx).cell_centers(phi.device, phi.dtype)
    p = centers - phi[..., None] * n
    return p[cross]


def zero_set_distance(phi_a: torch.Tensor, phi_b: torch.Tensor, dx: float) -> float:
    """Symmetric mean distance (m) between the zero sets of two distance fields on the same grid:
    the mean of |φ_b| over points of a's zero set and of |φ_a| over points of b's, averaged."""
    pa, pb = _interface_points(phi_a, dx), _interface_points(phi_b, dx)
    if pa.shape[0] == 0 or pb.shape[0] == 0:
        return float("inf")
    off = [0.5] * phi_a.dim()
    da = interpolate(phi_b, pa, dx, off).abs().mean()
    db = interpolate(phi_a, pb, dx, off).abs().mean()
    return float(0.5 * (da + db))


def surface_area(phi: torch.Tensor, dx: float, eps_cells: float = 1.5) -> float:
    """Area (m², or length in 2D, m) of a distance field's zero set: Σ δ_ε(φ)·|∇φ|·dx^d with the
    cosine delta of half-width ε = eps_cells·dx."""
    eps = eps_cells * dx
    delta = torch.where(phi.abs() < eps, (1 + torch.cos(math.pi * phi / eps)) / (2 * eps), torch.zeros_like(phi))
    return float((delta * central_gradient(phi, dx).norm(dim=-1)).sum()) * dx ** phi.dim()


# --------------------------------------------------------------------- the run
def open_levelset_dir(path) -> dict:
    """The manifest of a level-set directory (HighresError if it is not one)."""
    mpath = Path(path) / "manifest.json"
    try:
        m = json.loads(mpath.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise HighresError(mpath, "manifest.json", f"unreadable: {e}") from None
    if not isinstance(m, dict) or m.get("format") != FORMAT:
        raise HighresError(mpath, "format", f"expected {FORMAT!r}")
    if m.get("version") != VERSION:
        raise HighresError(mpath, "version", f"unsupported version {m.get('version')!r}")
    for key in ("grid_shape", "dx", "fps", "frames", "frames_written", "complete", "guide", "scale"):
        if key not in m:
            raise HighresError(mpath, key, "missing")
    return m


def is_levelset_dir(path) -> bool:
    """A directory whose manifest names the level-set format (``liquidctl highres`` output)."""
    try:
        m = json.loads((Path(path) / "manifest.json").read_text())
    except (OSError, UnicodeDecodeError, ValueError):
        return False
    return isinstance(m, dict) and m.get("format") == FORMAT


def levelset_scene_model(m: dict):
    """The model of the scene a level-set directory was made from (its guide's scene), for its solids;
    None when the guide is gone or unreadable (the level sets alone still render and export)."""
    try:
        guide = Sequence.open(m["guide"])
        model = parse_scene(guide.manifest["scene"], str(guide.path / "manifest.json")).model()
        size = [n * float(m["dx"]) for n in m["grid_shape"]]
    except (SequenceError, SceneError, OSError, KeyError, TypeError, ValueError):
        return None
    # the guide at that path must still be the one whose domain these level sets fill
    return model if np.allclose(list(model.grid.size), size, rtol=1e-6) else None


def levelset_frame(path: Path, i: int, m: dict) -> np.ndarray:
    """φ of frame i of the level-set directory ``path`` (manifest m): (nx, ny, nz) float32 m, or
    (nx, ny) for a 2D run; SequenceError naming the file when it is missing or does not match m."""
    f = Path(path) / "levelset" / levelset_name(i)
    try:
        phi, h = read_levelset(f)
    except ExrError as e:
        raise SequenceError(f, e.fieldname, e.message) from None
    shape = list(m["grid_shape"]) + [1] * (3 - len(m["grid_shape"]))
    if h["volumeShape"] != shape:
        raise SequenceError(f, "volumeShape", f"{h['volumeShape']} does not match the manifest's grid {m['grid_shape']}")
    return phi[:, :, 0] if len(m["grid_shape"]) == 2 else phi


def frame_stats(phi: torch.Tensor, particles: int, guide: Guide, i: int) -> dict:
    """Measurements of a fine level set φ (fine cells, m) against the guide's frame i."""
    fgrid, h = guide.fine.grid, guide.coarse.grid.dx
    guide_coarse = guide.coarse_distance(guide._particles(i)[0])
    guide_phi = guide.upsample_cells(guide_coarse)
    return {"particles": int(particles), "volume": volume(phi, fgrid.dx),
            "guide_volume": volume(guide_coarse, h),
            "guide_distance_cells": zero_set_distance(phi, guide_phi, fgrid.dx) / h,
            "area": surface_area(phi, fgrid.dx), "guide_area": surface_area(guide_phi, fgrid.dx)}


def write_frame(out: Path, i: int, state: State, guide: Guide, origin, path: Path | None = None,
                particles: bool = False) -> dict:
    """Write frame i's level set (the fine particles' quadratic particle level set, redistanced) as
    ``out/levelset/NNNNNN.exr`` (or ``path``); return its measurements against the guide's frame i.

    With ``particles`` the fine particles it was made from are kept too, as
    ``out/particles/NNNNNN.npz`` (``x`` (N, d) m, ``v`` (N, d) m/s, float32; ``id`` when the
    scene numbers its particles), written before the EXR so a frame's EXR implies its particles."""
    fgrid = guide.fine.grid
    if particles:
        extra = {} if state.id is None else {"id": state.id.cpu().numpy()}
        data = npz_bytes(x=state.x.cpu().numpy().astype(np.float32), v=state.v.cpu().numpy().astype(np.float32),
                         **extra)
        atomic_write_bytes(out / "particles" / f"{i:06d}.npz", data)
    phi = redistance(particle_levelset(fgrid, state.x, kernel="quadratic"), fgrid.dx)
    write_levelset(path or out / "levelset" / levelset_name(i), phi.cpu().numpy(), fgrid.dx, origin)
    return frame_stats(phi, state.x.shape[0], guide, i)


def resample_guide(guide: Guide, scene: Scene, j: int) -> State:
    """Guide frame j resampled at the fine spacing: ``scene.particles_per_cell`` jittered samples per fine
    cell (deterministic for the scene's seed and j) kept where the guide's level set is negative and
    outside solids, each with the guide's upsampled grid velocity there. Time j / fps."""
    fgrid, d = guide.fine.grid, guide.fine.grid.dim
    dev, dt = guide.fine.device, guide.fine.dtype
    gen = torch.Generator().manual_seed(scene.seed * 1_000_003 + j)
    ppc = scene.particles_per_cell
    corners = fgrid.cell_centers(dtype=torch.float64).reshape(-1, d) - 0.5 * fgrid.dx
    local = torch.rand((corners.shape[0], ppc, d), generator=gen, dtype=torch.float64)
    x = (corners[:, None, :] + local * fgrid.dx).reshape(-1, d).to(dev, dt)
    phi = guide.coarse_distance(guide._particles(j)[0])
    inside = interpolate(phi, x, guide.coarse.grid.dx, [0.5] * d) < 0
    inside &= guide.fine.solids.sdf(x) > guide.fine.margin
    x = x[inside]
    return State(x, g2p(fgrid, guide.frame(j)[0], x), j / guide.fps)


def _checkpoint_bytes(frame: int, state: State) -> bytes:
    return npz_bytes(frame=np.int64(frame), x=state.x.cpu().numpy(), v=state.v.cpu().numpy())


def prepare(guide_path, scale, out, device: str = "cpu", resume: bool = False):
    """Validate everything before any large allocation: (guide Sequence, coarse Scene, fine Scene,
    resume manifest or None). Raises HighresError / SequenceError naming the file or option."""
    scale = parse_scale(scale)
    seq = Sequence.open(guide_path, require_complete=True)
    if seq.frames_written < 1:
        raise HighresError(seq.path / "manifest.json", "frames", "the guide has no frames")
    coarse = guide_scene(seq)
    n0 = seq.read_frame(0)["x"].shape[0]
    need, have = estimate_bytes(n0, coarse.shape, scale), available_bytes(device)
    if need > 0.8 * have:
        fine_shape = "x".join(str(scale * n) for n in coarse.shape)
        raise HighresError("--scale", "scale", f"{scale} needs a {fine_shape} grid and ~{n0 * scale ** coarse.dim} "
                           f"particles, about {need / 2 ** 30:.1f} GiB; this machine has {have / 2 ** 30:.1f} GiB")
    fine = fine_scene(coarse, scale)
    out = Path(out)
    previous = None
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        if not resume:
            raise HighresError(out, "out", "exists (use --resume to continue an incomplete run, or another --out)")
        previous = open_levelset_dir(out)
        mpath = out / "manifest.json"
        if previous["complete"]:
            raise HighresError(mpath, "complete", "the run is complete; nothing to resume (use another --out)")
        if previous["guide"] != str(seq.path.resolve()):
            raise HighresError(mpath, "guide", f"the run was guided by {previous['guide']}, not {seq.path.resolve()}")
        if previous["scale"] != scale:
            raise HighresError(mpath, "scale", f"the run has scale {previous['scale']}, not {scale}")
    return seq, coarse, fine, previous


def run_frames(seq: Sequence, frames) -> int:
    """``--frames N``: the run covers the guide's first N frames (default: all of them)."""
    n = seq.frames_written
    if frames is None:
        return n
    if isinstance(frames, bool) or not isinstance(frames, int) or not 1 <= frames <= n:
        raise HighresError("--frames", "frames", f"must be an integer in 1..{n} (the guide's frames), got {frames!r}")
    return frames


def highres(guide_path, scale, out, band: float = DEFAULT_BAND, strength: float = DEFAULT_STRENGTH,
            device: str = "cpu", resume: bool = False, progress=None, frames: int | None = None,
            particles: bool = False) -> dict:
    """Run the guided fine simulation of the guide sequence at ``guide_path`` into ``out``.

    Writes one EXR per guide frame (frame 0: the seeded liquid). With
    ``resume`` an incomplete run of the same guide and scale continues from
    its checkpoint. ``progress(i, stats)`` is called after each frame is
    written. ``frames``: only the guide's first N frames. ``particles``: keep each frame's fine
    particles (:func:`write_frame`). Returns the final manifest.
    """
    seq, coarse, fine, previous = prepare(guide_path, scale, out, device, resume)
    n_frames = run_frames(seq, frames)
    scale = parse_scale(scale)
    out = Path(out)
    if previous is not None:
        if previous.get("chunk_frames") is not None:
            raise HighresError(out / "manifest.json", "chunk_frames", f"the run was made in chunks of "
                               f"{previous['chunk_frames']} frames; resume it with --chunk-frames")
        previous.setdefault("particles", False)                  # runs from before --particles kept none
        for key, value in (("band", float(band)), ("strength", float(strength)), ("frames", n_frames),
                           ("particles", bool(particles))):
            if previous.get(key) != value:
                raise HighresError(out / "manifest.json", key, f"the run has {previous.get(key)}, not {value}")
    cmodel, fmodel = coarse.model(device), fine.model(device)
    guide = Guide(seq, cmodel, fmodel, scale)
    force = GuideForce(guide, band, strength)
    fps, frames = guide.fps, n_frames
    start, state = 0, None
    if previous is not None:
        m = previous
        ck = out / "checkpoint.npz"
        if ck.is_file():
            try:
                with np.load(ck) as z:
                    c, x, v = int(z["frame"]), z["x"], z["v"]
            except (OSError, ValueError, KeyError, zipfile.BadZipFile, EOFError) as e:
                raise HighresError(ck, "checkpoint", f"unreadable: {e}") from None
            # the checkpoint is written after its frame's EXR and before the manifest: it is the truth
            start = c + 1
            state = State(torch.from_numpy(x).to(device), torch.from_numpy(v).to(device), c / fps)
    else:
        m = {"format": FORMAT, "version": VERSION, "dim": coarse.dim, "grid_shape": list(fine.shape),
             "dx": fine.dx, "origin": [0.0] * coarse.dim, "fps": fps, "frames": frames, "frames_written": 0,
             "complete": False, "guide": str(seq.path.resolve()), "scale": scale, "band": float(band),
             "strength": float(strength), "scene_name": seq.manifest.get("scene_name", coarse.name),
             "guide_grid_shape": list(coarse.shape), "seeding": "scene initial liquid at the fine spacing",
             "device": device, "particles": bool(particles), "stats": []}
        (out / "levelset").mkdir(parents=True, exist_ok=True)
        if particles:
            (out / "particles").mkdir()
        atomic_write_json(out / "manifest.json", m)
    if state is None:
        state = seed_particles(fine, device)
    for i in range(start, frames):
        t0 = time.perf_counter()
        infos = []
        if i > 0:
            state, infos = advance_to(state, fmodel, i / fps, forces=(force,))
        sim_s = time.perf_counter() - t0
        stats = write_frame(out, i, state, guide, m["origin"], particles=particles)
        atomic_write_bytes(out / "checkpoint.npz", _checkpoint_bytes(i, state))
        stats.update(seconds=time.perf_counter() - t0, simulate_seconds=sim_s, substeps=len(infos))
        m["frames_written"] = i + 1
        m["complete"] = i + 1 >= frames
        del m["stats"][i:]
        m["stats"].append(stats)
        atomic_write_json(out / "manifest.json", m)
        if progress is not None:
            progress(i, stats)
    return m
