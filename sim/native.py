"""Compiled CPU kernels (``native.cpp``) for the simulator's hot loops, with the eager torch code as fallback.

The particle transfers are most of a 3D step (issue 12): eager torch builds each
stencil's (2^d, N) index and weight tensors in a dozen passes over memory and
``grid_sample`` works one channel stack at a time; the kernels here compute each
particle's corners once. Also here: the quadratic B-spline splat of the shape level
set, the velocity extrapolation, the multigrid's operator, smoother, restriction
and coarse correction, the operator and smoother on listed cells (sim/cells.py), and the solids' CSG
distance (sim/solids.py). They are built on first use with torch's C++ extension loader
(g++ and ninja; cached under ``TORCH_EXTENSIONS_DIR``, by default
``~/.cache/torch_extensions``, once per checkout and source version: the build is
named after this file's path, because ninja rebuilds a shared one whenever a
process from another checkout loads it, about 70 s each time) and used
for CPU tensors that need no autograd. CUDA tensors, tensors that require grad,
a machine that cannot build them and ``LIQUIDCTL_NATIVE=0`` take the eager path;
:func:`disabled` switches them off for a block (tests and benchmarks compare
both paths). The transfers agree with it to float rounding, the grid kernels bit
for bit (tests/test_native.py), the listed cells' kernels and the CSG to float rounding (tests/test_cells.py,
tests/test_solids.py).
"""
from __future__ import annotations

import hashlib
import os
import sys
import threading
from pathlib import Path

import torch

from .switch import Switch

_SOURCE = Path(__file__).with_name("native.cpp")
_NAME = "liquidctl_native_" + hashlib.sha1(str(_SOURCE.resolve()).encode()).hexdigest()[:10]
_lock = threading.Lock()
_module = None
_failed = False
_enabled = Switch()


def module():
    """The compiled module, building it on first use; None where it cannot be used."""
    global _module, _failed
    if _module is not None or _failed:
        return _module
    if os.environ.get("LIQUIDCTL_NATIVE", "1") == "0":
        _failed = True
        return None
    with _lock:
        if _module is None and not _failed:
            try:
                from torch.utils.cpp_extension import load
                _module = load(_NAME, [str(_SOURCE)], extra_cflags=["-O3", "-fopenmp", "-mtune=native"],
                               extra_ldflags=["-fopenmp"], verbose=False)
            except Exception as exc:   # no compiler, no ninja, unwritable cache: the eager path still works
                _failed = True
                reason = str(exc).strip().splitlines()
                print(f"liquidctl: compiled transfers unavailable ({reason[0] if reason else type(exc).__name__}); "
                      "using torch's slower ones", file=sys.stderr)
    return _module


def usable(*tensors: torch.Tensor) -> bool:
    """Whether the compiled kernels take these tensors: CPU, float32/float64, no autograd, 2D or 3D."""
    if not _enabled:
        return False
    for t in tensors:
        if t.device.type != "cpu" or t.dtype not in (torch.float32, torch.float64):
            return False
        if t.requires_grad and torch.is_grad_enabled():
            return False
    return module() is not None


def disabled():
    """Use the eager torch path inside the block (the reference the compiled one is tested against)."""
    return _enabled.off()


def splat(x: torch.Tensor, values: torch.Tensor | None, dx: float, offset, shape,
          quadratic: bool = False, means: bool = False) -> torch.Tensor:
    """Σ_p w_pk · values_p (C channels) and Σ_p w_pk per sample k: (C + 1, *shape), weight sums last
    (a view of channels-last memory). ``means``: the C channels divided by the weight sums where those
    are positive and 0 elsewhere (contiguous; the weight sums still last).

    x (N, d) m; values (N, C) or None (weights only); ``offset`` cells of the first sample per axis.
    ``quadratic``: the weights of :func:`sim.transfer.quadratic_stencil` (3^d samples, 0 off the
    lattice) instead of the multilinear ones.
    """
    if values is None:
        values = x.new_zeros((x.shape[0], 0))
    return module().splat(x, values, float(dx), [float(o) for o in offset], [int(s) for s in shape], bool(quadratic),
                          bool(means))


def sample(fields: torch.Tensor, x: torch.Tensor, dx: float, offset) -> torch.Tensor:
    """Multilinear interpolation of fields (C, *shape) at x (N, d) m: (C, N)."""
    return module().sample(fields, x, float(dx), [float(o) for o in offset])


def sample_faces(faces: list[torch.Tensor], x: torch.Tensor, dx: float, offsets) -> torch.Tensor:
    """Each face lattice's stack faces[a] (C, *shape_a) interpolated at x (N, d) m: (C, N, d), component a from
    faces[a] (``offsets[a]``: that lattice's offsets in cells)."""
    return module().sample_faces(faces, x, float(dx), [[float(o) for o in off] for off in offsets])


def extrapolate(field: torch.Tensor, valid: torch.Tensor, layers: int | None,
                in_place: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`sim.extrapolate.extrapolate` of a stack field (B, *shape) over valid (*shape) bool;
    ``in_place``: written into ``field`` (contiguous)."""
    f, v = module().extrapolate(field, valid, -1 if layers is None else int(layers), bool(in_place))
    return f, v


def fill_enclosed_air(phi: torch.Tensor, weights: torch.Tensor, solid: torch.Tensor, full: float | None) -> torch.Tensor:
    """:func:`sim.levelset.fill_enclosed_air` (bit for bit): phi, weights (*shape, phi's dtype), solid (*shape) bool."""
    return module().fill_enclosed_air(phi, weights, solid, full is not None, 0.0 if full is None else float(full))


def poisson_apply(p: torch.Tensor, diag: torch.Tensor, up: list[torch.Tensor]) -> torch.Tensor:
    """:meth:`sim.pressure.Operator.apply`: diag·p − Σ_j c_ij p_j over cells (*shape), couplings ``up[a]`` to +a."""
    return module().poisson_apply(p, diag, up)


def poisson_smooth(x: torch.Tensor, b: torch.Tensor, inv_diag: torch.Tensor, up: list[torch.Tensor], colour: int):
    """One Gauss–Seidel half-sweep in place on the cells whose index sum has parity ``colour`` (x contiguous)."""
    module().poisson_smooth(x, b, inv_diag, up, int(colour))


def csg(x: torch.Tensor, ops: torch.Tensor, params: torch.Tensor, fields: torch.Tensor | None = None) -> torch.Tensor:
    """The values (V, N) m a postfix CSG program (sim/solids.py's :class:`~sim.solids.Program`: ``ops``
    (K, 3) int64, ``params`` in x's dtype) leaves at points x (N, d) m; ``fields`` (F, N): the
    per-point values its field ops read."""
    if fields is None:
        fields = x.new_empty((0, x.shape[0]))
    return module().csg(x, ops, params, fields)


def cell_values(field: torch.Tensor, x: torch.Tensor, dx: float) -> torch.Tensor:
    """:meth:`sim.grid.Grid.cell_values`: field (*shape) at the cell holding each point x (N, d) m, (N,)."""
    return module().cell_values(field, x, float(dx))


def cell_apply(p: torch.Tensor, diag: torch.Tensor, nb: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
    """:meth:`sim.cells.CellOperator.apply`: diag·p − Σ_k c[:, k]·p[nb[:, k]] over M listed cells (nb = M: none)."""
    return module().cell_apply(p, diag, nb, c)


def cell_smooth(x: torch.Tensor, b: torch.Tensor, inv_diag: torch.Tensor, nb: torch.Tensor, c: torch.Tensor,
                rows: torch.Tensor):
    """One Gauss–Seidel half-sweep in place on the listed cells ``rows`` (one colour; x contiguous)."""
    module().cell_smooth(x, b, inv_diag, nb, c, rows)


def restrict(r: torch.Tensor) -> torch.Tensor:
    """:func:`sim.pressure.restrict`: the sum over each block of 2^d cells (zero past the end), (ceil(n/2), …)."""
    return module().restrict_sum(r)


def prolong_add(x: torch.Tensor, xc: torch.Tensor, omega: float) -> torch.Tensor:
    """x + omega · :func:`sim.pressure.prolong` (xc, x.shape) in one pass."""
    return module().prolong_add(x, xc, float(omega))


def integrate_faces(u: list[torch.Tensor], x: torch.Tensor, dx: float, offsets, steps: int, dt: float) -> torch.Tensor:
    """``steps`` RK4 steps of dt for points x (N, d) m through the MAC face velocities u[a] (face lattice
    ``offsets[a]``): :func:`liquidctl.deform.integrate`, bit for bit, without its per-stage temporaries."""
    return module().integrate_faces(list(u), x, float(dx), [[float(o) for o in off] for off in offsets],
                                    int(steps), float(dt))


def lattice_index(x: torch.Tensor, rows: torch.Tensor | None, coords: list[torch.Tensor],
                  h: float) -> tuple[torch.Tensor, torch.Tensor]:
    """x[rows] (x (N, d) m; None: all points) in the rectilinear lattice of node coordinates coords[a] (K_a,)
    in cells of h metres: fractional indices (P, d) (:func:`liquidctl.deform._fractional_index`, clamped to
    the lattice) and their cells' row-major flat indices (P,) int64."""
    si, flat = module().lattice_index(x, rows, list(coords), float(h))
    return si, flat


def map_take(x: torch.Tensor, y: torch.Tensor, rows: torch.Tensor, si: torch.Tensor, flat: torch.Tensor, h: float,
             worst: list[torch.Tensor], ok: torch.Tensor | None, disp: torch.Tensor, tol: float) -> torch.Tensor:
    """For each point x[rows] at lattice indices si in cell flat (:func:`lattice_index`): where
    Σ_a 4 t_a(1 − t_a) worst[a][cell] ≤ tol (t: its place in the cell; and ``ok[cell]``, when given)
    y[row] = x[row] + h · the multilinear interpolant of disp (d, *nodes, cells) at si, in place.
    Returns the rows not taken, in order."""
    return module().map_take(x, y, rows, si, flat, float(h), list(worst), ok, disp, float(tol))
