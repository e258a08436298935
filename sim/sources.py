"""Liquid sources and sinks (scene ``[[source]]`` / ``[[sink]]``), and the particle ids they need.

A **source** is a region kept full of liquid moving at ``velocity`` (m/s)
while ``start <= t < end`` (s). While active it is a boundary of the flow:
its cells are closed to the pressure solve like a solid's and their faces
carry the source's velocity (``Model.face_velocity``), so the liquid next to
it receives exactly the inflow v·n through its surface. :func:`emit` tops it
up at the start of every sub-step: the region is divided into the bins the
initial liquid was seeded in (one sub-cell per particle when
``particles_per_cell`` is a d-th power, else whole cells holding that many),
and every bin short of its particles gets new, jittered ones, moving at the
source's velocity. The bins move with the source's liquid (bin b covers
(b + [0, 1))·dx/sub + v·(t − start)): its particles keep their bins, so a
bin is refilled only once its particle has left, the emitted liquid has the
seeding's density, and the inflow is ppc·|v|·area particles per second (a
lattice fixed on the grid would count a particle that moved into an
occupied bin and refill the one it left: a denser jet). The jitter is drawn
from a generator seeded by the scene seed, the source and the sub-step's
start time, so a run is deterministic and a resumed run emits the same
particles as an uninterrupted one.

A **sink** removes every particle inside it at the end of a sub-step
(:func:`drain`); it is no boundary: liquid flows into it as into air.

Particle **ids** (``State.id``, (N,) int64): seeded particles get 0..N−1,
emitted ones the next unused numbers (``State.next_id``); ids are never
reused, so frames can be matched particle by particle.
"""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field, replace

import torch

from .grid import Grid
from .solids import Shape, Solids


@dataclass(frozen=True)
class Source:
    """One source: ``shape`` (its region, m), ``velocity`` (d,) m/s, active for ``start <= t < end`` s;
    ``seed`` (the scene's) and ``index`` (its place in the scene) make its jitter deterministic."""

    shape: Shape
    velocity: tuple[float, ...]
    start: float = 0.0
    end: float = math.inf
    alpha: float = 0.6
    seed: int = 0
    index: int = 0
    _cells: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __getstate__(self):
        return self.__dict__ | {"_cells": {}}     # a copy in another process computes its own

    def active(self, t: float) -> bool:
        return self.start <= t < self.end

    def sdf(self, x: torch.Tensor) -> torch.Tensor:
        return self.shape.sdf(x, self.alpha)

    def inside(self, x: torch.Tensor) -> torch.Tensor:
        """(N,) bool: points x (N, d) m in the source (sdf < 0), the CSG run near it only."""
        return self.shape.inside(x, self.alpha)

    def cells(self, grid: Grid, device=None, dtype=torch.float32) -> torch.Tensor:
        """(grid.shape) bool: the cells whose centre (in ``dtype``) lies in the source, computed once per
        grid and kept (a sub-step asks twice; each was the region's CSG on all 15M cells of the paper's
        waterfall grid)."""
        key = Solids._grid_key(grid, device, dtype)
        if key not in self._cells:
            if len(self._cells) >= Solids.CELL_GRIDS * 2:      # two grids, two dtypes each
                self._cells.pop(next(iter(self._cells)))
            self._cells[key] = cell_mask(grid, self.sdf, device, dtype)
        return self._cells[key]

    @property
    def speed(self) -> float:
        return math.sqrt(sum(v * v for v in self.velocity))


@dataclass(frozen=True)
class Sink:
    """One sink: particles inside ``shape`` (m) are removed."""

    shape: Shape
    alpha: float = 0.6

    def sdf(self, x: torch.Tensor) -> torch.Tensor:
        return self.shape.sdf(x, self.alpha)

    def inside(self, x: torch.Tensor) -> torch.Tensor:
        """(N,) bool: points x (N, d) m in the sink (sdf < 0), the CSG run near it only."""
        return self.shape.inside(x, self.alpha)


def cell_mask(grid: Grid, shape_sdf, device=None, dtype=torch.float32) -> torch.Tensor:
    """(grid.shape) bool: cells whose centre lies inside the region of ``shape_sdf``."""
    c = grid.cell_centers(device, dtype).reshape(-1, grid.dim)
    return (shape_sdf(c) < 0).view(grid.shape)


def bins(dim: int, ppc: int) -> tuple[int, int]:
    """(sub-cells per axis, particles per bin) of the seeding: a d-th power ppc is stratified."""
    sub = round(ppc ** (1 / dim))
    return (sub, 1) if sub ** dim == ppc else (1, ppc)


def _generator(source: Source, t: float) -> torch.Generator:
    tbits = struct.unpack("<q", struct.pack("<d", float(t)))[0]
    return torch.Generator().manual_seed(hash((source.seed, source.index, tbits)) & (2 ** 63 - 1))


def bin_offset(source: Source, t: float) -> torch.Tensor:
    """(d,) float64 m: how far the source's bins have moved with its liquid by time t."""
    return torch.tensor(source.velocity, dtype=torch.float64) * (t - source.start)


def bin_coords(x: torch.Tensor, source: Source, grid: Grid, sub: int, t: float) -> torch.Tensor:
    """(N, d) int64 bin of each point x (N, d) m in the source's moving bins of size dx/sub."""
    return torch.floor((x.detach().cpu().to(torch.float64) - bin_offset(source, t)) / (grid.dx / sub)).long()


def bin_index(b: torch.Tensor, lo: torch.Tensor, span: torch.Tensor) -> torch.Tensor:
    """Row-major linear index (M,) int64 of bins b (M, d) within the box of bins [lo, lo + span)."""
    r = b - lo
    out = torch.zeros(b.shape[0], dtype=torch.int64)
    for a in range(b.shape[1]):
        out = out * span[a] + r[:, a]
    return out


def candidates(source: Source, grid: Grid, solids: Solids, ppc: int, t: float):
    """The source's fill at time t: jittered points (M, d) float64 m, ``cap`` per bin, in the moving bins
    whose most downstream point lies in the source (and centre in the domain), only those inside the
    source and outside solids, with each point's bin (M, d) int64, sorted by bin (a bin's candidates
    together, in draw order)."""
    d = grid.dim
    sub, cap = bins(d, ppc)
    bs = grid.dx / sub
    cells = source.cells(grid, dtype=torch.float64).nonzero()                  # (C, d)
    empty = torch.zeros(0, d, dtype=torch.float64), torch.zeros(0, d, dtype=torch.int64)
    if not cells.shape[0]:
        return empty
    off = bin_offset(source, t)
    lo = torch.floor(((cells.min(0).values - 1) * grid.dx - off) / bs).long()
    hi = torch.ceil(((cells.max(0).values + 2) * grid.dx - off) / bs).long()
    axes = [torch.arange(int(a), int(b)) for a, b in zip(lo, hi)]
    b = torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, d)
    centre = (b.to(torch.float64) + 0.5) * bs + off
    # a bin is filled while its most downstream point is in the source: its particle cannot have left
    # yet (a bin judged by its centre would be refilled when a particle jittered ahead of it left early)
    front = centre + 0.5 * bs * torch.sign(torch.tensor(source.velocity, dtype=torch.float64))
    size = torch.tensor(grid.size, dtype=torch.float64)
    b = b[(source.sdf(front) < 0) & (centre > 0).all(1) & (centre < size).all(1)]
    gen = _generator(source, t)
    jitter = torch.rand((b.shape[0], cap, d), generator=gen, dtype=torch.float64)
    pts = ((b[:, None, :].to(torch.float64) + jitter) * bs + off).reshape(-1, d)
    bb = b[:, None, :].expand(-1, cap, -1).reshape(-1, d)
    keep = (source.sdf(pts) < 0) & (solids.sdf(pts) > 0.05 * grid.dx)
    return pts[keep], bb[keep]


def emit(model, state):
    """Top up every active source (start of a sub-step at ``state.t``): the bins of its region short of
    their particles get new ones at the source's velocity, the particles already in it take that
    velocity. Returns the new :class:`sim.flip.State` (new particles appended, with new ids)."""
    grid, t = model.grid, state.t
    ppc = round(model.params.rest_particles_per_cell())
    sub, cap = bins(grid.dim, ppc)
    x, v, ids, next_id = state.x, state.v, state.id, state.next_id
    for src in model.sources:
        if not src.active(t):
            continue
        vel = torch.tensor(src.velocity, dtype=v.dtype, device=v.device)
        inside = src.inside(x)
        v = torch.where(inside[:, None], vel.expand_as(v), v)
        pts, bb = candidates(src, grid, model.solids, ppc, t)
        if not pts.shape[0]:
            continue
        # how many particles each candidate bin holds now; the first (cap − count) candidates of a bin are added
        lo = bb.min(0).values
        span = bb.max(0).values - lo + 1
        bin_id = bin_index(bb, lo, span)
        # only the particles within a bin of the candidates' box can be in one of their bins
        off, bs = bin_offset(source=src, t=t), grid.dx / sub
        first, last = ((b * bs + off).to(device=x.device, dtype=x.dtype) for b in (lo - 1, lo + span + 1))
        near = ((x >= first) & (x <= last)).all(1)
        have = bin_coords(x[near], src, grid, sub, t)
        inbox = ((have >= lo) & (have < lo + span)).all(1)
        have = bin_index(have[inbox], lo, span)
        have = have[torch.isin(have, bin_id)]
        uniq, counts = torch.unique(have, return_counts=True)
        count = torch.zeros_like(bin_id)
        pos = torch.searchsorted(uniq, bin_id).clamp_max(max(len(uniq) - 1, 0))
        if len(uniq):
            count = torch.where(uniq[pos] == bin_id, counts[pos], count)
        rank = torch.arange(len(bin_id)) - torch.searchsorted(bin_id, bin_id)       # place within its bin
        new = pts[rank < cap - count].to(dtype=x.dtype, device=x.device)
        if not new.shape[0]:
            continue
        x = torch.cat([x, new])
        v = torch.cat([v, vel.expand(new.shape[0], -1)])
        if ids is not None:
            ids = torch.cat([ids, torch.arange(next_id, next_id + new.shape[0], dtype=torch.int64, device=ids.device)])
        next_id += new.shape[0]
    return replace(state, x=x, v=v, id=ids, next_id=next_id)


def drain(model, state):
    """Remove the particles inside any sink (end of a sub-step). Returns the new state."""
    if not model.sinks or not state.x.shape[0]:
        return state
    gone = torch.zeros(state.x.shape[0], dtype=torch.bool, device=state.x.device)
    for s in model.sinks:
        gone |= s.inside(state.x)
    if not bool(gone.any()):
        return state
    keep = ~gone
    return replace(state, x=state.x[keep], v=state.v[keep], id=None if state.id is None else state.id[keep])


def carry(model, x_old: torch.Tensor, x: torch.Tensor, v: torch.Tensor, dt: float):
    """The liquid of an active source moves at the source's velocity: particles inside one at the
    sub-step's start (x_old (N, d) m) end at x_old + v·dt with velocity v, instead of the advected
    ``x`` (N, d) (which near the region's edges blends the flow outside it), unless that would put
    them in a solid or out of the domain. Keeping them on the moving bins is what makes the inflow
    exactly the seeding's density (see :func:`emit`). ``x`` and ``v`` are the caller's own and are
    written in place, at the source's particles only (not two N×d selects a sub-step). Returns ``(x, v)``."""
    for src in model.sources:
        if not src.active(model.t):
            continue
        at = src.inside(x_old).nonzero().squeeze(1)
        if not at.numel():
            continue
        vel = torch.tensor(src.velocity, dtype=x.dtype, device=x.device)
        moved = x_old[at] + dt * vel
        ok = model.solids.sdf(moved) > model.margin
        at, moved = at[ok], moved[ok]
        x[at] = moved
        v[at] = vel
    return x, v
