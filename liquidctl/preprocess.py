"""Fluid shape preprocessing of §4 and the downsampling of §6.

From the particles of frame K: the level set, its morphological opening by
3 cells (splashes go), the main body, the three particle subsets the user's
strokes refer to — solid boundary B, free surface S, medial axis/surface M —
and a distance field (cells) to each subset for the objective of eq. 2.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from sim.flip import Model
from sim.grid import shifted
from sim.levelset import FAR, godunov_update, opening, particle_levelset, redistance
from sim.transfer import gather, sample_cells, splat, stencil

SUBSETS = {"boundary": "B", "free_surface": "S", "medial": "M"}


@dataclass
class Frame:
    """A preprocessed keyframe.

    x: (N, d) particles (m); phi: (*shape) opened level set (m);
    main: (N,) bool, particles of the main body; subsets: name → (N,) bool;
    distance: name → (*shape) unsigned distance to that subset (cells);
    phi_full: (*shape) the level set before the opening (m): the liquid the user sees and picks;
    rays: its 3D ray scene for lifting screen input, built on first use (:func:`liquidctl.lift.frame_rays`).
    """

    x: torch.Tensor
    phi: torch.Tensor
    main: torch.Tensor
    subsets: dict
    distance: dict
    phi_full: torch.Tensor | None = None
    rays: object = None


def unsigned_distance(model: Model, points: torch.Tensor, iterations: int | None = None) -> torch.Tensor:
    """Distance (cells) from each cell centre to the nearest of ``points`` (M, d) m.

    Exact for cells whose centre is within one cell of a point (brute force
    over the 2^d cells around each point), then propagated outward with
    Godunov sweeps (first order, like :func:`sim.levelset.redistance`).
    """
    grid = model.grid
    big = FAR * grid.dx
    d = torch.full((_numel(grid.shape),), big, dtype=points.dtype, device=points.device)
    if points.shape[0]:
        idx = stencil(points, grid.dx, grid.shape, [0.5] * grid.dim).idx
        centers = grid.cell_centers(points.device, points.dtype).reshape(-1, grid.dim)
        dist = (centers[idx] - points[None]).norm(dim=-1)
        d = d.scatter_reduce(0, idx.reshape(-1), dist.reshape(-1), "amin")
    return _propagate(d.view(grid.shape), grid.dx, iterations) / grid.dx


def _numel(shape) -> int:
    n = 1
    for s in shape:
        n *= s
    return n


def _propagate(d: torch.Tensor, dx: float, iterations: int | None) -> torch.Tensor:
    """Godunov sweeps of |∇d| = 1 from fixed seed values (cells with d < FAR·dx)."""
    big = FAR * dx
    fixed = d < big
    n = max(d.shape) * 2 if iterations is None else iterations
    dim = d.dim()
    for _ in range(n):
        u = godunov_update([torch.minimum(shifted(d, a, -1, fill=big), shifted(d, a, 1, fill=big))
                            for a in range(dim)], dx)
        new = torch.where(fixed, d, torch.minimum(d, u))
        if torch.equal(new, d):
            break
        d = new
    return d


def medial_cells(dist_in: torch.Tensor, min_depth: float) -> torch.Tensor:
    """Ridge cells of an inside-distance field (cells), in the spirit of Adams et al. 2007.

    A distance field has |∇d| = 1 except on its medial axis, where the slopes
    from opposite sides of the surface meet and cancel; a cell is medial
    where the central-difference gradient drops below 0.75 and it lies
    deeper than ``min_depth`` cells.
    """
    g2 = torch.zeros_like(dist_in)
    for a in range(dist_in.dim()):
        lo = shifted(dist_in, a, -1)
        hi = shifted(dist_in, a, 1)
        n = dist_in.shape[a]
        central = (hi - lo) / 2
        # one-sided at the grid's ends
        central.narrow(a, 0, 1).copy_((hi - dist_in).narrow(a, 0, 1))
        central.narrow(a, n - 1, 1).copy_((dist_in - lo).narrow(a, n - 1, 1))
        g2 = g2 + central * central
    return (g2 < 0.75 ** 2) & (dist_in > min_depth)


def preprocess(model: Model, x: torch.Tensor, open_cells: float = 3.0, band: float = 1.5) -> Frame:
    """Preprocess frame particles x (N, d) m for editing (§4 "Fluid Shape Preprocessing").

    ``open_cells``: radius of the opening (cells; 0: none): liquid thinner than about twice it is
    not part of the main body. ``band`` (cells) is how close to a solid or to the air a particle
    must be to belong to B or S.
    """
    grid = model.grid
    h = grid.dx
    phi = redistance(particle_levelset(grid, x), h)
    phi_open = opening(phi, h, open_cells) if open_cells > 0 else phi
    phi_p = sample_cells(grid, phi_open, x)
    main = phi_p < 0.5 * h
    solid_d = model.solids.sdf(x)
    # air distance: the liquid level set with solids counted as liquid, so walls are not "free surface"
    centers = grid.cell_centers(x.device, x.dtype).reshape(-1, grid.dim)
    solid_grid = model.solids.sdf(centers).view(grid.shape)
    air = redistance(torch.minimum(phi_open, solid_grid), h, iterations=int(band) + 4)
    air_p = sample_cells(grid, air, x)
    B = main & (solid_d < band * h)
    S = main & (air_p > -band * h)
    # the medial axis is that of the whole boundary, solids included
    ridge = medial_cells(torch.minimum(-phi_open, solid_grid) / h, min_depth=1.0)
    M = main & grid.cell_values(ridge, x)
    subsets = {"boundary": B, "free_surface": S, "medial": M}
    distance = {k: unsigned_distance(model, x[m]) for k, m in subsets.items()}
    return Frame(x, phi_open, main, subsets, distance, phi)


def downsample(model: Model, x: torch.Tensor, phi: torch.Tensor, factor: int = 2, iterations: int = 10) -> torch.Tensor:
    """A smaller particle set with the same shape (§6): (M, d) metres.

    Candidates are the centres of a grid ``factor`` times coarser that lie in
    the liquid (phi < 0); each iteration moves every candidate to the
    kernel-weighted mean of the original particles around it (a tent of
    radius one coarse cell, gathered through a coarse lattice of weighted
    moments), which removes the aliasing of picking one particle per cell.
    """
    grid = model.grid
    H = grid.dx * factor
    shape = tuple(max(2, round(n / factor)) for n in grid.shape)
    axes = [(torch.arange(n, dtype=x.dtype, device=x.device) + 0.5) * H for n in shape]
    cand = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, grid.dim)
    cand = cand[sample_cells(grid, phi, cand) < 0]
    if not len(cand):                    # no liquid in phi (an opening can take it all)
        return cand
    # moments of the originals on the coarse lattice (sample points at coarse cell centres)
    st = stencil(x, H, shape, [0.5] * grid.dim)
    W = splat(st, None)
    Mx = torch.stack([splat(st, x[:, a]) for a in range(grid.dim)])
    for _ in range(iterations):
        cs = stencil(cand, H, shape, [0.5] * grid.dim)
        wsum = gather(W, cs)
        mean = gather(Mx, cs).T / wsum.clamp_min(1e-12)[:, None]
        cand = torch.where(wsum[:, None] > 1e-9, mean, cand)
    return cand
