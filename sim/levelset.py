"""Liquid level sets: particles → signed distance, redistancing, morphology, volume.

Fields are cell-centred, shape ``grid.shape``, metres, negative inside the liquid.
"""
from __future__ import annotations

import math

import torch

from . import native
from .grid import Grid, neighbour_views, shifted
from .transfer import quadratic_stencil, splat, stencil
from .window import liquid_window

FAR = 1e3  # "no information" distance, in cells


def particle_levelset(grid: Grid, x: torch.Tensor, kernel: str = "quadratic", return_weights: bool = False,
                      box: tuple[slice, ...] | None = None):
    """Zhu & Bridson (2005) particle level set.

    φ(c) = |c − x̄(c)| − r, x̄ the kernel-weighted mean of the particles near
    cell centre c. Two kernels:

    - ``"quadratic"`` (B-spline, support 1.5 cells, r = 0.5·dx): the liquid's
      shape for measuring, editing and rendering. The level-set volume of a
      dam break stays within about 1 % as its particles disorder.
    - ``"linear"`` (tent, support 1 cell, r = 0.38·dx): the simulator's free
      surface for the pressure solve. It hugs the particles; the wider kernel
      there let the liquid spread (+5 % volume over a 2 s dam break), while
      as a measure the tent loses 6 % (holes open between scattered particles).

    Cells no particle reaches get +FAR·dx. Only the sign and the values next
    to the interface are meaningful; call :func:`redistance` for a distance field.
    ``return_weights``: also return the kernel weight sums per cell (*shape),
    the particle density the volume correction reads (sim/density.py).

    ``box``: the cells ``grid.shape[box]`` alone, (*box's shape), equal to
    ``particle_levelset(grid, x)[box]`` up to rounding at the cost of the box's cells, not the grid's.
    Quadratic kernel: particles off the box are skipped by the kernel, whose samples off the lattice
    weigh 0 (the guided re-simulation's shape term, every sub-step). Linear kernel: the tent clamps to
    the lattice, so every particle must lie more than a cell inside the box or on the domain's walls
    (a sub-step's window, sim/window.py); then it is bit for bit the whole grid's on the compiled path.
    """
    if kernel not in ("quadratic", "linear"):
        raise ValueError(f"unknown kernel {kernel!r}")
    radius = 0.5 if kernel == "quadratic" else 0.38
    if box is None:
        shape, offset = grid.shape, [0.5] * grid.dim
    else:                                          # the box's first cell centre, in cells
        ranges = [range(*b.indices(n)) for b, n in zip(box, grid.shape)]
        shape, offset = tuple(len(r) for r in ranges), [0.5 + r.start for r in ranges]
    if native.usable(x) and x.shape[1] in (2, 3):
        sums = native.splat(x, x, grid.dx, offset, shape, quadratic=kernel == "quadratic")
        wsum, mean = sums[-1], torch.movedim(sums[:-1], 0, -1)
    else:
        st = quadratic_stencil(x, grid.dx, shape, offset) if kernel == "quadratic" else stencil(x, grid.dx, shape, offset)
        wsum = splat(st, None)
        mean = torch.stack([splat(st, x[:, a]) for a in range(grid.dim)], dim=-1)
    # |c − x̄| − r on the cells particles reach only (a few per cent of a paper-sized grid's), by the same
    # operations on those cells' values as over the whole lattice: bit for bit that (tests/test_levelset.py)
    at = (wsum > 0).view(-1).nonzero().squeeze(1)
    idx = torch.unravel_index(at, shape)
    centers = torch.stack([((torch.arange(n, device=x.device, dtype=x.dtype) + o) * grid.dx)[i]
                           for n, o, i in zip(shape, offset, idx)], dim=-1)   # grid.cell_centers() at those cells
    m = mean.reshape(-1, grid.dim)[at] / wsum.reshape(-1)[at].clamp_min(1e-12)[:, None]
    phi = torch.full(shape, FAR * grid.dx, dtype=x.dtype, device=x.device)
    phi.view(-1)[at] = (centers - m).norm(dim=-1) - radius * grid.dx
    return (phi, wsum) if return_weights else phi


def fill_enclosed_air(phi: torch.Tensor, weights: torch.Tensor, solid: torch.Tensor,
                      full: float | None = None) -> torch.Tensor:
    """The simulator's free surface without spurious air cells: an air cell becomes liquid when it holds
    particles (``weights`` > 0) and has no air neighbour (every axis neighbour fluid, solid or outside the
    domain), or when its weight sum reaches ``full``, the rest particles per cell (a cell holding a whole
    cell's worth of particles is liquid, wherever their mean lies).

    phi: (*shape) m; weights: (*shape) kernel weight sums of :func:`particle_levelset`; solid: (*shape) bool.
    Returns phi with those cells set to −|phi| (any negative value would do for an enclosed cell: all its
    faces are fluid–fluid or closed, so no ghost-fluid θ reads it).

    Why: x̄ of a few jittered particles strays from the cell centre, and most of all by a wall, where the
    tent stencil is clamped (a particle in the half cell by the wall puts its whole weight on the wall's
    cell), so now and then |c − x̄| exceeds the 0.38·dx radius in the middle of the liquid (the seeded
    64-cell dam-break column has one such cell on its floor). The pressure solve reads it as a
    bubble at p = 0 and the whole column feels the sink: the released column's initial face flux came out
    35 % below the exact value that step (tests/test_dambreak_validation.py). Where two walls meet the
    same happens to a cell that does touch air: particles pushed out of both walls sit 0.05·dx from
    them, x̄ a whole 0.57·dx from the centre, and the cell, read as air, swallows all the liquid that
    reaches it (thousands of particles in one corner cell of a 48-cell dam break after 4 s, a fifth of
    the volume lost by 8 s; tests/test_volume.py). Counted as liquid, its pressure pushes back and the
    volume correction spreads the particles out again.
    """
    if native.usable(phi, weights) and phi.dim() <= 3 and weights.dtype == phi.dtype:
        return native.fill_enclosed_air(phi, weights, solid, full)
    air = (phi >= 0) & ~solid
    touches_air = None
    for lo, hi in neighbour_views(air.to(phi.dtype)):        # outside the domain reads 0: a wall, not air
        t = (lo + hi) > 0
        touches_air = t if touches_air is None else touches_air | t
    hole = air & ~touches_air & (weights > 0)
    if full is not None:
        hole = hole | (air & (weights >= full))
    return torch.where(hole, -phi.abs().clamp_min(torch.finfo(phi.dtype).tiny), phi)


def _interface_distance(phi: torch.Tensor, dx: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Distance estimate in cells next to a sign change, by linear interpolation per axis."""
    inv2 = torch.zeros_like(phi)
    for a in range(phi.dim()):
        best = torch.full_like(phi, float("inf"))
        for k in (-1, 1):
            nb = shifted(phi, a, k, fill=float("nan"))
            cross = (nb * phi < 0) | ((nb == 0) & (phi != 0))
            theta = phi / (phi - nb)
            best = torch.where(cross, torch.minimum(best, theta.abs() * dx), best)
        inv2 = inv2 + torch.where(torch.isfinite(best), 1.0 / best.clamp_min(1e-6 * dx) ** 2, torch.zeros_like(best))
    at = inv2 > 0
    return at, torch.where(at, inv2.clamp_min(1e-30).rsqrt(), torch.zeros_like(phi))


def godunov_update(neighbour_min: list[torch.Tensor], dx: float) -> torch.Tensor:
    """Solve Σ_a ((u − m_a)⁺)² = dx² for u, m_a the smaller neighbour distance along axis a."""
    s, _ = torch.sort(torch.stack(neighbour_min, dim=0), dim=0)
    u = s[0] + dx
    if len(neighbour_min) >= 2:
        u2 = (s[0] + s[1] + torch.sqrt((2 * dx * dx - (s[0] - s[1]) ** 2).clamp_min(0))) / 2
        u = torch.where(u > s[1], u2, u)
    if len(neighbour_min) >= 3:
        t = s[0] + s[1] + s[2]
        u3 = (t + torch.sqrt((t * t - 3 * (s[0] ** 2 + s[1] ** 2 + s[2] ** 2 - dx * dx)).clamp_min(0))) / 3
        u = torch.where(u > s[2], u3, u)
    return u


def redistance(phi: torch.Tensor, dx: float, iterations: int | None = None) -> torch.Tensor:
    """Signed distance with the sign of ``phi`` (|∇φ| = 1), by Jacobi sweeps of Godunov's scheme.

    Cells next to the interface keep their linearly interpolated distance;
    each iteration propagates distance by about one cell, so ``iterations``
    bounds the band that is exact (default: the whole grid). Cells beyond it
    hold FAR·dx with their sign.
    """
    if iterations is None:
        iterations = max(phi.shape) + 2
    sign = torch.where(phi < 0, -1.0, 1.0).to(phi.dtype)
    at, d0 = _interface_distance(phi, dx)
    big = FAR * dx
    d = torch.where(at, d0, torch.full_like(phi, big)).reshape(-1)
    # Jacobi sweeps on the cells that can change only: a cell whose neighbours kept their values computes
    # the update it computed before, which it already holds, so each sweep visits the neighbours of the
    # cells the last one changed (first: of the interface cells), not the whole field. The updates are
    # the same element-wise operations on those cells: bit for bit the sweeps over every cell.
    shape, fixed, s_flat = phi.shape, at.reshape(-1), sign.reshape(-1)
    strides = [math.prod(shape[a + 1:]) for a in range(phi.dim())]
    changed = fixed.nonzero().squeeze(1)
    for _ in range(iterations):
        cells = _neighbours_of(changed, shape, strides) & ~fixed
        idx = cells.nonzero().squeeze(1)
        if not idx.numel():
            break
        a_list = []
        for a, st in enumerate(strides):
            coord = (idx // st) % shape[a]
            sides = []
            for step, inside in ((-1, coord > 0), (1, coord < shape[a] - 1)):
                nb = torch.where(inside, idx + step * st, idx)
                # outside the lattice or across the interface: no distance from there
                same = inside & (s_flat[nb] == s_flat[idx])
                dn = d[nb]
                sides.append(torch.where(same, dn, torch.full_like(dn, big)))
            a_list.append(torch.minimum(sides[0], sides[1]))
        u = godunov_update(a_list, dx)
        old = d[idx]
        new = torch.minimum(old, u.clamp_max(big))
        moved = new != old
        changed = idx[moved]
        if not changed.numel():
            break
        d[changed] = new[moved]
    return sign * d.view(shape)


def _neighbours_of(cells: torch.Tensor, shape, strides) -> torch.Tensor:
    """The axis neighbours of the flat cell indices ``cells`` in a lattice of ``shape``: (prod(shape),) bool."""
    out = torch.zeros(math.prod(shape), dtype=torch.bool, device=cells.device)
    for a, st in enumerate(strides):
        coord = (cells // st) % shape[a]
        out[cells[coord > 0] - st] = True
        out[cells[coord < shape[a] - 1] + st] = True
    return out


def band_levelset(grid: Grid, x: torch.Tensor, iterations: int, kernel: str = "quadratic") -> torch.Tensor:
    """``redistance(particle_levelset(grid, x, kernel), grid.dx, iterations)`` (*grid.shape, m), bit for
    bit on the CPU, computed on the particles' cells and ``iterations`` + 3 more around them only.

    Past a cell beyond the kernel's reach no particle gives φ a value and the band's distance never
    arrives, so every cell there holds +FAR·dx in the whole grid's field too, and its sweeps stop at
    the same iteration. (A paper-grid waterfall's target level set took 20 s a frame on all 15M cells.)
    """
    if not x.shape[0]:                   # no liquid: every cell is far outside it
        return torch.full(grid.shape, FAR * grid.dx, dtype=x.dtype, device=x.device)
    win = liquid_window(grid, x, iterations + 3, align=1)
    if win is None:
        return redistance(particle_levelset(grid, x, kernel), grid.dx, iterations)
    out = torch.full(grid.shape, FAR * grid.dx, dtype=x.dtype, device=x.device)
    out[win.cells] = redistance(particle_levelset(grid, x, kernel, box=win.cells), grid.dx, iterations)
    return out


def erode(phi: torch.Tensor, dx: float, cells: float) -> torch.Tensor:
    """Shrink the liquid of a distance field by ``cells`` cells (re-distanced)."""
    return redistance(phi + cells * dx, dx, iterations=int(cells) + 4 + max(phi.shape) // 4)


def dilate(phi: torch.Tensor, dx: float, cells: float) -> torch.Tensor:
    """Grow the liquid of a distance field by ``cells`` cells (re-distanced)."""
    return redistance(phi - cells * dx, dx, iterations=int(cells) + 4 + max(phi.shape) // 4)


def opening(phi: torch.Tensor, dx: float, cells: float = 3) -> torch.Tensor:
    """Morphological opening (erode then dilate): removes features thinner than ~2·cells."""
    return dilate(erode(phi, dx, cells), dx, cells)


def volume(phi: torch.Tensor, dx: float) -> float:
    """Liquid volume (m^d) of a level set, with a one-cell smoothed Heaviside."""
    frac = (0.5 - phi / dx).clamp(0.0, 1.0)
    return float(frac.sum()) * dx ** phi.dim()
