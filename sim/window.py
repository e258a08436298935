"""The liquid's window: the block of cells a sub-step's grid work needs.

At the paper's grids most of the domain is air (the waterfall at 240×400×160 is
liquid in a few per cent of its 15M cells), yet the transfers, the level set,
the extrapolations and the boundaries of a sub-step ran over every cell and
face. A :class:`Window` is the box of cells around the particles, ``margin``
cells wider on every side (clamped to the domain), and :func:`sim.flip.step`
does that work on it alone.

Why the answer is the whole grid's, bit for bit (tests/test_window.py): every
grid quantity of a sub-step is local (a splat reaches one cell from a
particle, an extrapolation layer one face, the pressure solve runs on the
fluid's bounding box already), and beyond that reach the whole grid holds
values no particle reads. A margin of ``Params.layers()`` + 2·⌈cfl⌉ + 4
cells (9 at the defaults; a force hook's ``window_align`` more) keeps both
the extrapolations' reach and the advection's midpoint lookups inside the
window, so the edge of the window is never seen. (A midpoint would have to
travel the margin less a cell in half a sub-step, about 16 times what the CFL
step allows: a run that far gone is unstable with or without the window.) The
window's cells sit at whole-cell offsets ``lo`` from the domain's, and a
lattice coordinate x/dx − offset minus a whole number is exact in floating
point, so the compiled kernels compute the very same weights; the eager path
(CUDA, autograd) rescales grid_sample's coordinates by the lattice's size and
agrees to float rounding.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .grid import Grid
from .switch import Switch


_enabled = Switch()


def disabled():
    """Inside the block sub-steps work on the whole grid, and so do the band level sets and the locality
    weight that use windows (sim.levelset.band_levelset, liquidctl.guided.support_weight): the
    references they are tested against."""
    return _enabled.off()


@dataclass(frozen=True)
class Window:
    """Cells ``lo[a] <= i < hi[a]`` of ``grid`` (the domain's)."""

    grid: Grid
    lo: tuple[int, ...]
    hi: tuple[int, ...]

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(h - l for l, h in zip(self.lo, self.hi))

    @property
    def local(self) -> Grid:
        """The window as a grid of its own (its shape, the domain's dx)."""
        return Grid(self.shape, self.grid.dx)

    @property
    def cells(self) -> tuple[slice, ...]:
        return tuple(slice(l, h) for l, h in zip(self.lo, self.hi))

    def faces(self, axis: int) -> tuple[slice, ...]:
        """The window's faces normal to ``axis`` in the domain's face grid ``axis`` (one more along it)."""
        return tuple(slice(l, h + (1 if a == axis else 0)) for a, (l, h) in enumerate(zip(self.lo, self.hi)))

    def crop_cells(self, t: torch.Tensor) -> torch.Tensor:
        """A cell field (*grid.shape) on the window: (*shape), contiguous."""
        return t[self.cells].contiguous()

    def crop_faces(self, u: list[torch.Tensor]) -> list[torch.Tensor]:
        """A face field on the window's faces, each contiguous."""
        return [ua[self.faces(a)].contiguous() for a, ua in enumerate(u)]


def margin_cells(extrapolate_layers: int, cfl: float) -> int:
    """Cells of air a window keeps around the particles (see the module docstring)."""
    return int(extrapolate_layers) + 2 * math.ceil(cfl) + 4


#: Window bounds are rounded out to multiples of this many cells (of lcm(ALIGN, a force hook's
#: ``window_align``)), so the window of the next sub-step is mostly the same one and the boundary's
#: crops are reused (Model.crop).
ALIGN = 8
#: A window holding more than this fraction of the grid's cells is not worth its crops: the whole grid.
MAX_FRACTION = 0.6


def liquid_window(grid: Grid, x: torch.Tensor, margin: int, align: int = ALIGN) -> Window | None:
    """The window of particles x (N, d) m: their cells and ``margin`` more on every side, rounded out to
    multiples of ``align`` cells and clamped to the grid. None (the whole grid) when it would hold more
    than :data:`MAX_FRACTION` of the cells, a position is not finite, there are no particles or windows
    are :func:`disabled`."""
    if not _enabled or not x.shape[0]:
        return None
    bounds = [m.tolist() for m in torch.aminmax(x, dim=0)]      # one pass (amin, amax: 0.28 s at 10.7M)
    if not all(math.isfinite(v) for row in bounds for v in row):    # the whole grid, as it always was
        return None
    lo, hi = [], []
    for a, n in enumerate(grid.shape):
        first = math.floor(bounds[0][a] / grid.dx) - margin
        last = math.floor(bounds[1][a] / grid.dx) + margin
        lo.append(max(first // align * align, 0))
        hi.append(min((last // align + 1) * align, n))
    if any(h <= l for l, h in zip(lo, hi)) or math.prod(h - l for l, h in zip(lo, hi)) > MAX_FRACTION * math.prod(grid.shape):
        return None
    return Window(grid, tuple(lo), tuple(hi))
