"""Volume correction: implicit density projection of the particles' positions.

Why. The pressure projection makes the *grid* velocity divergence-free, but
it sees only velocities, never where the particles are. Interpolation and
time-stepping errors let particles drift together a little each step; the
solver cannot see the compressed clumps, nothing pushes them apart, and the
liquid the particles mark shrinks. A 2D dam break at 128×64 lost 22 % of its
occupied cells and 24 % of its level-set area in 8 s (particles per bulk
cell 4.0 → 5.2); a 3D one at 48×24×24 lost 8 % and 12 %.

Method (Kugelstadt, Longva, Thuerey, Bender, "Implicit Density Projection for
Volume Conserving Liquids", IEEE TVCG 27(4), 2021; arXiv 2019). The
particles themselves carry the density. At the start of a step the particle
density of cell c, relative to the rest density, is

    ρ_c / ρ₀ = (Σ_p W(x_c − x_p)) / n₀

with W the tent (multilinear) kernel of one-cell support — its weights of a
particle sum to 1, so a cell of the seeded liquid holds n₀ =
``particles_per_cell`` on average. A displacement field d (m) that restores
ρ₀ must expand each cell's volume by the factor ρ/ρ₀, i.e. (to first order)

    ∇·d = e,   e = κ (ρ/ρ₀ − 1)                 in the bulk,
               e = κ s max(ρ/ρ₀ − 1, 0)         in cells next to air,

(κ = ``volume_relax``, s = SURFACE_WEIGHT = ½, see below)

and, being a pure correction, is a gradient d = −∇ψ. That is a second
Poisson equation on the same liquid as the pressure:

    −∇²ψ = e   in the liquid,   ψ = 0 at the free surface (φ = 0),
    ∂ψ/∂n = 0  at solids and domain walls (no particle is pushed into them).

Discretised exactly like the pressure (sim/pressure.py: the same cells, the
same ghost-fluid face weights w, so the same matrix A and multigrid
hierarchy), with ψ̃ = ψ / dx:

    (A ψ̃)_c = dx · e_c,     d_f = −w_f (ψ̃_j − ψ̃_i)    on each face f = (i, j),

and each particle moves by d interpolated at its position, after advection.
Velocities are left untouched (the paper's position-only variant): the
correction injects no momentum, so a liquid at rest stays at rest and
FLIP's velocity memory never learns the push. The other candidate measured,
the same ψ as a divergence source of the main solve (u += d/Δt on the grid,
so it reaches the particles' velocities), kept the 2D volume alike but left
a tank at rest 1.6× faster-moving after 2 s (4.5 vs 2.8 mm/s mean speed).

Choices and why:

- In the bulk the error is signed: over-dense cells push out, sparse ones
  pull in, and the kernel's noise averages out. Clamping it to over-density
  everywhere (as a first try) kept the noise's positive half only and
  inflated the 2D dam break by 40 %.
- At the free surface only over-density is corrected (the max(·, 0)): those
  cells are partly empty and read as under-dense, so pulling them in would
  contract the surface (measured: leaving them out entirely lost 36 % in
  5 s, as a shallow layer is mostly surface cells). They are corrected at
  half rate, since the clamped noise there still has a positive mean.
- κ (``volume_relax``) is the fraction of the error corrected per sub-step.
  The kernel estimate is noisy at a few particles per cell; correcting all
  of it every sub-step shakes particles, a fraction converges over a few
  sub-steps (the error grows far slower than that).
- The solve is short (``volume_max_iter`` = 1 CG iteration on the shared
  multigrid, i.e. one optimally scaled V-cycle): the correction needs the
  smooth part of ψ, and the next sub-step corrects what is left. Two
  iterations moved the 8 s figures within their scatter between variants
  (about ±0.5 %) and made the 2D step 5 % dearer.
- The displacement is extrapolated past the fluid cells like the velocity
  (and zeroed on closed faces). Left at zero on the first air face, the
  push stopped there and piled particles up just below it, in cells the
  level set then counted as air: a 3D dam break still lost 6 % that way.
- The displacement is capped at ``volume_max_shift`` cells per sub-step so a
  degenerate clump cannot throw particles across the CFL bound.

The correction depends only on the particle positions at the start of the
step and on static parameters, so runs stay deterministic and a resumed run
takes the same steps as an uninterrupted one.
"""
from __future__ import annotations

import torch

from .grid import Grid, neighbour_views
from .pressure import PoissonSystem


#: Surface cells are corrected at this fraction of the bulk rate: their clamped error is noise cut at zero, whose
#: mean is positive, so at full rate it spreads the surface (2D dam break, 8 s: +2.0 % occupied cells; +1.5 % at ½).
SURFACE_WEIGHT = 0.5


def density_ratio(weights: torch.Tensor, rest_particles_per_cell: float) -> torch.Tensor:
    """ρ/ρ₀ per cell from the tent-kernel weight sums ``weights`` (*shape), particles per cell (dimensionless)."""
    return weights / float(rest_particles_per_cell)


def density_error(ratio: torch.Tensor, fluid: torch.Tensor, solid: torch.Tensor, relax: float) -> torch.Tensor:
    """e = κ·(ρ/ρ₀ − 1) on fluid cells, κ·SURFACE_WEIGHT·max(ρ/ρ₀ − 1, 0) in those next to air, 0 elsewhere.

    ratio: (*shape) ρ/ρ₀; fluid, solid: (*shape) bool. Returns the volume
    fraction (dimensionless) each cell should gain (> 0) or give up (< 0).
    """
    air = (~fluid & ~solid).to(ratio.dtype)
    surface = None
    for lo, hi in neighbour_views(air):          # outside the domain counts as wall, not air
        t = (lo + hi) > 0
        surface = t if surface is None else surface | t
    e = ratio - 1.0
    # a surface cell is partly empty, so it reads as under-dense: only its over-density is real
    e = torch.where(surface, SURFACE_WEIGHT * e.clamp_min(0.0), e)
    return torch.where(fluid, relax * e, torch.zeros_like(e))


def density_displacement(grid: Grid, system: PoissonSystem, error: torch.Tensor, tol: float, max_iter: int
                         ) -> tuple[list[torch.Tensor], int]:
    """Solve (A ψ̃) = dx·e and return the face displacement d = −w ∇ψ̃ (list of face tensors, m) and CG iterations.

    error: (*shape) dimensionless, 0 off the fluid; ``system``: the step's
    Poisson matrix (shared with the pressure solve). d is zero on closed faces.
    """
    if not bool((error != 0).any()):
        return [error.new_zeros(grid.face_shape(a)) for a in range(grid.dim)], 0
    psi, iters, _ = system.solve(grid.dx * error, tol, max_iter)
    return [-g for g in system.gradient(psi)], iters


def cap_shift(d: torch.Tensor, limit: float) -> torch.Tensor:
    """Scale per-particle displacements d (N, dim) m down to at most ``limit`` metres long (direction
    kept), in place; returns d. (In place because at the paper's grids each N×dim temporary is
    hundreds of MB: 0.55 s of a 10.7M-particle sub-step went to this line's four.)"""
    scale = d.norm(dim=1, keepdim=True).clamp_min_(limit).reciprocal_().mul_(limit).clamp_max_(1.0)
    return d.mul_(scale)
