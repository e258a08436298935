"""Particle ↔ grid transfer with (bi/tri)linear weights on staggered grids.

Positions ``x`` are (N, d) metres; a sample grid is given by its shape and the
offset, in cells, of its first sample from the world origin (0.5 on axes where
the samples sit at cell centres, 0 on the axis normal to a face grid).
"""
from __future__ import annotations

import itertools

import torch

from .grid import Grid, corner_offsets


def stencil(x: torch.Tensor, dx: float, shape: tuple[int, ...], offset) -> tuple[torch.Tensor, torch.Tensor]:
    """Linear-interpolation stencil of each particle on a sample lattice.

    Returns ``idx`` (N, 2**d) flat sample indices and ``w`` (N, 2**d) weights
    summing to 1 per particle. Points outside the lattice use the nearest
    boundary cell of samples (clamped), so the stencil is always valid.
    """
    d = x.shape[1]
    dims = torch.tensor(shape, device=x.device)
    q = x / dx - torch.as_tensor(offset, dtype=x.dtype, device=x.device)
    base = torch.floor(q).long()
    base = torch.minimum(torch.clamp(base, min=0), dims - 2)
    frac = (q - base.to(x.dtype)).clamp(0.0, 1.0)
    corners = corner_offsets(d, x.device)                       # (K, d)
    cidx = base[:, None, :] + corners[None]                     # (N, K, d)
    w = torch.where(corners[None].bool(), frac[:, None, :], 1.0 - frac[:, None, :]).prod(-1)
    return _flatten(cidx, shape), w


def quadratic_stencil(x: torch.Tensor, dx: float, shape: tuple[int, ...], offset) -> tuple[torch.Tensor, torch.Tensor]:
    """Quadratic B-spline stencil (3**d samples, support 1.5 cells) on a sample lattice.

    Returns ``idx`` (N, 3**d) and ``w`` (N, 3**d); samples outside the lattice
    get weight 0 (weights then sum to less than 1 near the boundary).
    """
    d = x.shape[1]
    dims = torch.tensor(shape, device=x.device)
    q = x / dx - torch.as_tensor(offset, dtype=x.dtype, device=x.device)
    base = torch.floor(q + 0.5).long() - 1
    offs = torch.tensor(list(itertools.product(range(3), repeat=d)), device=x.device)
    cidx = base[:, None, :] + offs[None]                        # (N, K, d)
    t = (q[:, None, :] - cidx.to(x.dtype)).abs()
    w = torch.where(t < 0.5, 0.75 - t * t, 0.5 * (1.5 - t).clamp_min(0) ** 2).prod(-1)
    inside = ((cidx >= 0) & (cidx < dims)).all(-1)
    w = w * inside
    cidx = torch.minimum(cidx.clamp_min(0), dims - 1)
    return _flatten(cidx, shape), w


def _flatten(cidx: torch.Tensor, shape) -> torch.Tensor:
    d = cidx.shape[-1]
    strides = torch.ones(d, dtype=torch.long, device=cidx.device)
    for a in range(d - 2, -1, -1):
        strides[a] = strides[a + 1] * shape[a + 1]
    return (cidx * strides).sum(-1)


def face_offset(dim: int, axis: int) -> list[float]:
    off = [0.5] * dim
    off[axis] = 0.0
    return off


def splat(idx: torch.Tensor, w: torch.Tensor, values: torch.Tensor | None, shape) -> torch.Tensor:
    """Σ_p w_pk · value_p into a flat lattice of ``shape`` (values None → weights)."""
    n = 1
    for s in shape:
        n *= s
    contrib = w if values is None else w * values[:, None]
    out = torch.zeros(n, dtype=w.dtype, device=w.device)
    out.index_add_(0, idx.reshape(-1), contrib.reshape(-1))
    return out.view(shape)


def gather(field: torch.Tensor, idx: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Interpolate a lattice field at the particles of a stencil: (N,)."""
    return (field.reshape(-1)[idx] * w).sum(-1)


def p2g(grid: Grid, x: torch.Tensor, v: torch.Tensor) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """Particle velocities (N, d) m/s → face velocities and face weight sums.

    Faces with zero weight received no particle; their velocity is 0.
    """
    u, wsum = [], []
    for a in range(grid.dim):
        shape = grid.face_shape(a)
        idx, w = stencil(x, grid.dx, shape, face_offset(grid.dim, a))
        num = splat(idx, w, v[:, a], shape)
        den = splat(idx, w, None, shape)
        u.append(torch.where(den > 0, num / den.clamp_min(1e-12), torch.zeros_like(num)))
        wsum.append(den)
    return u, wsum


def g2p(grid: Grid, u: list[torch.Tensor], x: torch.Tensor) -> torch.Tensor:
    """Face velocities → velocity at each particle, (N, d) m/s."""
    out = []
    for a in range(grid.dim):
        idx, w = stencil(x, grid.dx, grid.face_shape(a), face_offset(grid.dim, a))
        out.append(gather(u[a], idx, w))
    return torch.stack(out, dim=-1)


def sample_cells(grid: Grid, field: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Linear interpolation of a cell-centred field at points x (N, d): (N,)."""
    idx, w = stencil(x, grid.dx, grid.shape, [0.5] * grid.dim)
    return gather(field, idx, w)
