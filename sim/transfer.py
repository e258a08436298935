"""Particle ↔ grid transfer with B-spline weights on staggered lattices.

Positions ``x`` are (N, d) metres; a sample lattice is given by its shape and
the offset, in cells, of its first sample from the world origin (0.5 on axes
where the samples sit at cell centres, 0 on the axis normal to a face grid).
A :class:`Stencil` (flat sample indices and weights per particle) is built
once per particle set and lattice and reused for every transfer on it.
:func:`interpolate`, :func:`g2p` and :func:`p2g` without given stencils take the
compiled kernels of :mod:`sim.native` where they can (CPU, no autograd): the same
arithmetic, to float rounding.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from . import native
from .grid import Grid


@dataclass
class Stencil:
    """``idx`` (K, N) flat sample indices and ``w`` (K, N) weights on a lattice of ``shape``.

    Samples-major layout: every product and sum runs over contiguous rows of
    N particles (with N innermost, broadcasting over tiny axes of 2 or 3 is
    ~25× slower in torch on a CPU).
    """

    idx: torch.Tensor
    w: torch.Tensor
    shape: tuple[int, ...]


def _outer(ia: list[torch.Tensor], wa: list[torch.Tensor], shape) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-axis indices/weights (K1, N) → flat indices/weights (K1**d, N), last axis fastest.

    Indices are int32: half the memory traffic of int64 (lattices stay far below 2³¹ samples).
    """
    k1, n = ia[0].shape
    d = len(ia)
    idx = w = None
    stride = 1
    for a in range(d - 1, -1, -1):
        view = [1] * d + [n]
        view[a] = k1
        ti, tw = (ia[a].int() * stride).view(view), wa[a].view(view)
        idx = ti if idx is None else idx + ti
        w = tw if w is None else w * tw
        stride *= shape[a]
    return idx.reshape(-1, n), w.reshape(-1, n)


def stencil(x: torch.Tensor, dx: float, shape: tuple[int, ...], offset) -> Stencil:
    """Multilinear stencil (2**d samples; weights sum to 1).

    Points outside the lattice use its nearest boundary cell of samples
    (clamped), so the stencil is always valid.
    """
    ia, wa = [], []
    for a in range(x.shape[1]):
        q = x[:, a] / dx - offset[a]
        base = torch.floor(q).clamp(0, shape[a] - 2)
        f = (q - base).clamp(0.0, 1.0)
        b = base.long()
        ia.append(torch.stack([b, b + 1]))
        wa.append(torch.stack([1 - f, f]))
    return Stencil(*_outer(ia, wa, shape), tuple(shape))


def quadratic_stencil(x: torch.Tensor, dx: float, shape: tuple[int, ...], offset) -> Stencil:
    """Quadratic B-spline stencil (3**d samples, support 1.5 cells).

    Samples outside the lattice get weight 0 (weights then sum to less than 1
    near the boundary).
    """
    ia, wa = [], []
    for a in range(x.shape[1]):
        q = x[:, a] / dx - offset[a]
        base = torch.floor(q + 0.5).long() - 1
        i = base[None] + torch.arange(3, device=x.device)[:, None]
        t = (q[None] - i.to(x.dtype)).abs()
        w = torch.where(t < 0.5, 0.75 - t * t, 0.5 * (1.5 - t).clamp_min(0) ** 2)
        w = w * ((i >= 0) & (i < shape[a]))
        ia.append(i.clamp(0, shape[a] - 1))
        wa.append(w)
    return Stencil(*_outer(ia, wa, shape), tuple(shape))


def face_offset(dim: int, axis: int, origin=None) -> list[float]:
    """Offsets (cells) of face lattice ``axis``; ``origin``: of a window's faces, its first cell (d ints)."""
    off = [0.5] * dim
    off[axis] = 0.0
    if origin is not None:
        off = [o + c for o, c in zip(off, origin)]
    return off


def face_stencils(grid: Grid, x: torch.Tensor) -> list[Stencil]:
    return [stencil(x, grid.dx, grid.face_shape(a), face_offset(grid.dim, a)) for a in range(grid.dim)]


def splat(st: Stencil, values: torch.Tensor | None) -> torch.Tensor:
    """Σ_p w_pk · value_p onto the lattice (values None → the weights themselves)."""
    n = 1
    for s in st.shape:
        n *= s
    contrib = st.w if values is None else st.w * values[None]
    out = torch.zeros(n, dtype=st.w.dtype, device=st.w.device)
    out.index_add_(0, st.idx.reshape(-1), contrib.reshape(-1))
    return out.view(st.shape)


def gather(field: torch.Tensor, st: Stencil) -> torch.Tensor:
    """Interpolate a lattice field (or a stack (B, *shape) of fields) at the stencil's particles: (N,) or (B, N)."""
    if field.dim() == len(st.shape):
        return (field.reshape(-1)[st.idx] * st.w).sum(0)
    return (field.reshape(field.shape[0], -1)[:, st.idx] * st.w).sum(1)


def interpolate(fields: torch.Tensor, x: torch.Tensor, dx: float, offset) -> torch.Tensor:
    """Multilinear interpolation of a lattice field (*shape) or stack (C, *shape) at x (N, d): (N,) or (C, N).

    One fused ``grid_sample`` call (no per-sample temporaries); its border
    padding clamps exactly like :func:`stencil`. No forward-mode derivative:
    the editing code that needs one uses :func:`stencil` / its own lookups.
    """
    if native.usable(fields, x) and x.shape[1] in (2, 3):
        single = fields.dim() == x.shape[1]
        out = native.sample(fields[None] if single else fields, x, dx, offset)
        return out[0] if single else out
    return _sample(fields, x.flip(-1), dx, offset)


def _sample(fields: torch.Tensor, xr: torch.Tensor, dx: float, offset) -> torch.Tensor:
    """:func:`interpolate` at points given with their axes reversed, xr (N, d) = x.flip(-1) (what
    ``grid_sample`` takes: one flip serves every component of :func:`g2p`)."""
    n, d = xr.shape
    shape = fields.shape[-d:]
    single = fields.dim() == d
    f = (fields[None] if single else fields)[None].to(xr.dtype)           # (1, C, *shape)
    # align_corners: lattice index i sits at 2i / (size − 1) − 1, one multiply-add from x in metres
    # (an axis of one sample reads that sample wherever x is)
    scale = torch.tensor([2 / (dx * (k - 1)) if k > 1 else 0.0 for k in reversed(shape)],
                         dtype=xr.dtype, device=xr.device)
    shift = torch.tensor([-2 * float(o) / (k - 1) - 1 if k > 1 else 0.0
                          for k, o in zip(reversed(shape), reversed(list(offset)))], dtype=xr.dtype, device=xr.device)
    g = torch.addcmul(shift, xr, scale).view((1,) * (d - 1) + (1, n, d))
    out = torch.nn.functional.grid_sample(f, g, mode="bilinear", padding_mode="border", align_corners=True)
    out = out.reshape(f.shape[1], n)
    return out[0] if single else out


def p2g(grid: Grid, x: torch.Tensor, v: torch.Tensor, stencils: list[Stencil] | None = None, origin=None):
    """Particle velocities (N, d) m/s → face velocities and face weight sums.

    Faces with zero weight received no particle; their velocity is 0. ``origin`` (d ints): ``grid`` is
    a window (sim/window.py) whose first cell is the domain's cell ``origin``; x stays in the domain's
    metres.
    """
    fast = not stencils and native.usable(x, v)

    def axis(a):
        off = face_offset(grid.dim, a, origin)
        if fast:                       # the same means, in one pass over the faces
            mean, den = native.splat(x, v[:, a:a + 1], grid.dx, off, grid.face_shape(a), means=True)
            return mean, den
        st = stencils[a] if stencils else stencil(x, grid.dx, grid.face_shape(a), off)
        num, den = splat(st, v[:, a]), splat(st, None)
        return torch.where(den > 0, num / den.clamp_min(1e-12), torch.zeros_like(num)), den

    out = [axis(a) for a in range(grid.dim)]
    return [o[0] for o in out], [o[1] for o in out]


def g2p(grid: Grid, u: list[torch.Tensor], x: torch.Tensor, origin=None) -> torch.Tensor:
    """Face velocities → velocity at each particle, (N, d) m/s. ``u`` entries may be stacks (B, ...) → (B, N, d).
    ``origin``: u is a window's face field (see :func:`p2g`).

    (Measured: the fused grid_sample beats a gather through the P2G stencils.)
    """
    offsets = [face_offset(grid.dim, a, origin) for a in range(grid.dim)]
    if native.usable(x, *u) and grid.dim in (2, 3):
        single = u[0].dim() == grid.dim
        out = native.sample_faces([ua[None] if single else ua for ua in u], x, grid.dx, offsets)
        return out[0] if single else out
    xr = x.flip(-1)
    return torch.stack([_sample(ua, xr, grid.dx, off) for ua, off in zip(u, offsets)], dim=-1)


def sample_cells(grid: Grid, field: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Linear interpolation of a cell-centred field at points x (N, d): (N,)."""
    return interpolate(field, x, grid.dx, [0.5] * grid.dim)
