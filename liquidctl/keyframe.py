"""Keyframe design (Algorithm 1): controls on frame K → optimised V → post-warped frame."""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, replace

import numpy as np
import torch

from sim.flip import Model
from sim.grid import Grid
from sim.levelset import band_levelset, volume

from .basis import BasisField, n_params
from .controls import Control, basis_centres
from .deform import jacobian_volume_change, post_warp, warp_velocity
from .lm import levenberg_marquardt
from .objective import make_residual
from .preprocess import Frame, downsample, preprocess


@dataclass
class EditParams:
    """User parameters of one edit (the session's ``params``; see docs/formats.md)."""

    f0: float = 0.5             # locality: minimum fade rate, 1/cells (Fig. 7)
    width: float = 4.0          # 3D stroke patch width W, cells
    depth_alpha: float = 1.0    # 3D depth fall-off α (Fig. 15)
    w_r: float = 0.01           # eq. 8 weight
    w_l: float = 0.1            # eq. 9 weight
    w_a: float = 1e-3           # axis regularisation (not in the paper; keeps far liquid still)
    n_a: int = 10               # Euler steps of D⁻¹
    n_bases: int = 20           # cap on force bases (§7: one per grid spacing of sketch; 10 starved long strokes)
    window: int = 50            # w of §5.1
    open_cells: float = 3.0     # radius of the opening of §4 (cells; 0: none): thinner liquid is no main body
    ramp_slope: float = 1.0     # F'(1) of §5.1
    warp_steps: int = 10        # RK4 steps of the post-warp
    epsilon: float = 2.0        # solid ramp thickness, cells
    max_iter: int = 100
    gtol: float = 1e-3          # stop at ‖∇E‖ < gtol …
    plateau: float = 1e-2       # … or when 5 iterations lower E by less than this, relative (0: off)
    restore: int = 0            # frames after K pulled back to the parent (issue 13; 0: none, today's behaviour)
    restore_tol: float = 0.5    # cells: how close the restored surface must come to the parent's to splice back
    radius: float = 3.0         # velocity edits: cells around the brushed region the target reaches (issue 13 §3)
    design_resolution: int = 0  # cells along the longest axis of the grid the keyframe is designed on (0: the simulation's)

    @classmethod
    def from_dict(cls, d: dict) -> "EditParams":
        return cls(**d)

    def as_dict(self) -> dict:
        return asdict(self)


#: LM's damping scale for keyframe solves (:func:`liquidctl.lm.levenberg_marquardt`'s ``scaling``;
#: "diag" until session 9, which stopped on the damping's slow tail: see the README's LM paragraph)
SCALING = "max"
#: the plateau rule of the reference path (``solve_controls(reference=True)``), the default before session 9
REFERENCE_PLATEAU = 2e-3


def design_dx(model: Model, params: EditParams) -> float:
    """The cell size (m) of the grid an edit is designed on (:func:`design_model`)."""
    R = params.design_resolution
    return max(model.grid.size) / R if R else model.grid.dx


def design_model(model: Model, params: EditParams) -> Model:
    """The model on the grid the keyframe is designed on: ``params.design_resolution`` cells along the
    domain's longest axis, the simulation's own grid when 0.

    The paper designs on a grid a quarter of the simulation's per axis (Table 1's caption; §6's
    downsampled data): the bases, the opening of §4, the solid ramp and every other length in cells
    are then in that grid's cells, so a session authored on a coarse simulation reaches as far, and
    resolves as much, at a finer one. Same solids, pose and domain; θ is in the design grid's cells."""
    if not params.design_resolution:
        return model
    dx = design_dx(model, params)
    # covering the whole domain (rounded down, the last design cells would stop short of a wall)
    return replace(model, grid=Grid(tuple(max(2, math.ceil(s / dx - 1e-6)) for s in model.grid.size), dx))


def design_set(model: Model, design: Model, x: torch.Tensor) -> torch.Tensor:
    """The particles (M, d) m the keyframe is designed with: the §6 downsampling of the frame's to the
    simulation's particle density on the design grid (its ``rest_particles_per_cell`` per design cell:
    1/64 of the particles at a quarter of the cells per axis and 8 a cell, Table 1's reduction); the
    frame's own where that would take fewer than one a simulation cell (a design grid less than
    ``rest_particles_per_cell``^(1/d) times coarser, or the simulation's own)."""
    g = model.grid
    factor = design.grid.dx / g.dx / model.params.rest_particles_per_cell() ** (1 / g.dim)
    if design is model or factor < 1:
        return x
    phi = band_levelset(g, x, 8)
    return downsample(model, x, phi, factor=factor).to(x.dtype)


def design_frame(model: Model, x: torch.Tensor, params: EditParams) -> tuple[Model, Frame]:
    """The keyframe x (N, d) m preprocessed (§4) for its design: (design model, its :class:`Frame`)."""
    design = design_model(model, params)
    return design, preprocess(design, design_set(model, design, x), params.open_cells)


def initial_theta(centres: torch.Tensor, dim: int) -> torch.Tensor:
    """Bases at the centres with zero axes (V = 0, D = identity) and f² = 0.1."""
    theta = torch.zeros(centres.shape[0], n_params(dim), dtype=centres.dtype, device=centres.device)
    theta[:, :dim] = centres
    theta[:, -1] = math.sqrt(0.1)
    return theta


@dataclass
class KeyframeResult:
    x: torch.Tensor            # (N, d) m, the post-warped frame
    theta: torch.Tensor        # (N_bases, k) basis parameters (cells)
    report: dict


def solve_controls(model: Model, frame: Frame, controls: list[Control], params: EditParams, on_step=None,
                   reference: bool = False):
    """Optimise the bases for ``controls`` on a frame preprocessed on the design grid (:func:`design_frame`;
    ``model`` is the simulation's, controls in design cells): (θ, LMReport).

    ``on_step(iteration, θ, E)`` sees every accepted LM step (:func:`liquidctl.lm.levenberg_marquardt`).
    ``reference`` solves as before issue 12 (the reference Jacobian path, LM's per-iteration
    diagonal scaling and the 0.2 % plateau rule, whatever ``params.plateau``), what
    ``bench/edit_bench.py`` times the solver against."""
    dt = torch.float32     # the residual and Jacobian; LM solves its normal equations in float64
    model = design_model(model, params)
    if tuple(frame.phi.shape) != model.grid.shape:
        raise ValueError(f"the frame was preprocessed on a {tuple(frame.phi.shape)} grid, the design grid is {model.grid.shape}")
    field = BasisField(model.solids, model.grid.dx, model.grid.dim, params.f0, params.epsilon)
    controls = [Control(c.kind, c.points.to(dt), c.target, None if c.source is None else c.source.to(dt),
                        None if c.laplacian is None else c.laplacian.to(dt),
                        None if c.weights is None else c.weights.to(dt)) for c in controls]
    distance = {k: v.to(dt) for k, v in frame.distance.items()}
    theta0 = initial_theta(basis_centres(controls, params.n_bases), model.grid.dim)
    fun = make_residual(field, distance, controls, params.n_a, params.w_r, params.w_l, params.w_a, reference)
    return levenberg_marquardt(fun, theta0, params.max_iter, params.gtol,
                               ptol=REFERENCE_PLATEAU if reference else params.plateau, on_step=on_step,
                               scaling="diag" if reference else SCALING)


def mean_spacing(x: torch.Tensor, max_queries: int = 200_000) -> float:
    """Mean nearest-neighbour distance of a particle set (m).

    Above ``max_queries`` particles the mean is taken over an evenly strided subset of them (each
    still against all particles), which agrees with all of them to three digits. The tree is built
    without median splits (they doubled the build on a frame's particles; the distances are exact
    either way) and queried on torch's threads: the spacing figure had been over half of a
    whole-frame edit's time.
    """
    from scipy.spatial import cKDTree

    pts = x.detach().cpu().double().numpy()
    stride = max(1, -(-len(pts) // max_queries))
    d, _ = cKDTree(pts, balanced_tree=False).query(pts[::stride], k=2, workers=torch.get_num_threads())
    return float(np.mean(d[:, 1]))


def warp(model: Model, params: EditParams, theta: torch.Tensor, x: torch.Tensor, fraction: float = 1.0,
         exact: bool = True, steps: int | None = None) -> torch.Tensor:
    """D(x) of the bases θ for particles x (N, d) m (:func:`liquidctl.deform.post_warp`) on the design
    grid (``model`` is the simulation's), in ``steps`` RK4 steps (default ``params.warp_steps``)."""
    design = design_model(model, params)
    field = BasisField(design.solids, design.grid.dx, design.grid.dim, params.f0, params.epsilon)
    return post_warp(field, theta, x, params.warp_steps if steps is None else steps, design.grid, design.solids,
                     fraction, exact=exact)


def edit_keyframe(model: Model, x: torch.Tensor, controls: list[Control], params: EditParams,
                  theta: torch.Tensor | None = None, frame: Frame | None = None) -> KeyframeResult:
    """Algorithm 1 on frame particles x (N, d) m of the simulation's ``model``; ``frame`` and the controls
    are on the design grid (:func:`design_frame`). With ``theta`` given the solve is skipped (replay)."""
    if theta is None:
        preprocess_ms = None
        if frame is None:                 # callers that preprocess (and lift) themselves report that time
            t0 = time.perf_counter()
            frame = design_frame(model, x, params)[1]
            preprocess_ms = (time.perf_counter() - t0) * 1e3
        theta, rep = solve_controls(model, frame, controls, params)
        solve = dict(rep.as_dict(), design_particles=int(frame.x.shape[0]))
        if preprocess_ms is not None:
            solve["preprocess_ms"] = preprocess_ms
    else:
        solve = {"status": "replayed"}
    grid, design = model.grid, design_model(model, params)
    t2 = time.perf_counter()
    field = BasisField(design.solids, design.grid.dx, grid.dim, params.f0, params.epsilon)
    u = warp_velocity(field, theta, design.grid, x.dtype)          # the warp's V, also the volume check's
    x_new = post_warp(field, theta, x, params.warp_steps, design.grid, design.solids, u=u)
    warp_ms = (time.perf_counter() - t2) * 1e3
    v0 = volume(band_levelset(grid, x, 8), grid.dx)
    v1 = volume(band_levelset(grid, x_new, 8), grid.dx)
    s0, s1 = mean_spacing(x), mean_spacing(x_new)
    dv = jacobian_volume_change(u, x, params.warp_steps, design.grid)
    report = dict(solve, warp_ms=warp_ms, volume_change=dv,
                  levelset_volume_change=(v1 - v0) / v0, spacing_change=(s1 - s0) / s0,
                  max_displacement=float((x_new - x).norm(dim=1).max()) if x.shape[0] else 0.0)
    if design is not model:
        report["design_grid"] = "x".join(str(n) for n in design.grid.shape)
    return KeyframeResult(x_new, theta, report)
