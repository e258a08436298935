"""Baseline: PhiFlow's own FLIP liquid recipe on our dam-break scene.

Times the FLIP step that PhiFlow 3 ships as its liquid example (``demos/flip_liquid.py``
upstream, PhiFlow >= 3): scatter particle velocities onto a staggered grid, fill the
empty faces with ``field.finite_fill``, scatter an occupancy mask, add gravity, project
with ``fluid.make_incompressible(..., active=occupied)`` (its default ``Solve()``),
apply the FLIP delta to the particles, advect them with ``advect.finite_rk4`` and push
them back inside the domain with ``fluid.boundary_push``.

PhiFlow 3 no longer has a ``phi.physics.flip`` module; the recipe above, built from
``phi.field`` / ``phi.physics.fluid`` / ``phi.physics.advect``, is what replaced it.

Differences from the upstream demo, all to match our scene and our run mode:
  * metres instead of cell units: domain ``Box(x=2, y=1[, z=1])``; the boundary-push
    separation is half a cell (the demo's ``separation=.5`` in cell units);
  * no obstacle; the walls keep the demo's zero velocity extrapolation, i.e. closed
    walls that are free-slip except for a slight drag on particles within half a cell
    of a wall (PhiFlow 3.4's projection rejects a normal/tangential extrapolation;
    see ``_build``). ``boundary_push`` returns escaped particles half a cell inside;
  * the step runs eagerly (the demo wraps it in ``@jit_compile``), torch backend, CPU;
  * fixed ``dt = 1/120`` s, the step our own simulator takes.

Only PhiFlow's default pressure-solver settings are used; nothing is tuned.

Run standalone for JSON results on 2D 128 and 3D 64::

    python bench/phiflow_baseline.py
"""

from __future__ import annotations

import contextlib
import json
import time
import warnings

DT = 1.0 / 120.0
GRAVITY = 9.81


def available() -> bool:
    """True if PhiFlow (``phi``) with its torch backend imports."""
    try:
        import phi  # noqa: F401
        import phi.torch.flow  # noqa: F401
    except Exception:
        return False
    return True


def _phiflow_version() -> str:
    try:
        from importlib.metadata import version

        return version("phiflow")
    except Exception:
        import phi

        return getattr(phi, "__version__", "unknown")


@contextlib.contextmanager
def _int32_index_overflow_fix():
    """Work around PhiML's int32 flat-index overflow (tum-pbs/PhiML issue #15, open PR #16).

    ``NumPyBackend.ravel_multi_index`` casts the flattened index back to the input's
    (int32) dtype. When the pressure matrix is compressed, the flattened index is
    ``row * n_cells + col``, which overflows once ``n_cells**2 > 2**31`` (more than
    46340 cells, e.g. our 3D 64x32x32 grid), and ``make_incompressible`` dies with
    ``ValueError: index -2147450880 is out of bounds``. Inside this context, inputs
    whose flat index cannot fit their dtype are widened to int64 first; every other
    call is unchanged. This only makes the 3D case run; it changes no maths.
    """
    import numpy as np
    from phiml.backend._numpy_backend import NumPyBackend

    original = NumPyBackend.ravel_multi_index

    def ravel_multi_index(self, multi_index, shape, mode="undefined"):
        dtype = getattr(multi_index, "dtype", None)
        if dtype is not None and np.issubdtype(dtype, np.integer):
            flat_size = 1
            for size in shape:
                flat_size *= int(size)
            if flat_size - 1 > np.iinfo(dtype).max:
                multi_index = np.asarray(multi_index).astype(np.int64)
        return original(self, multi_index, shape, mode)

    NumPyBackend.ravel_multi_index = ravel_multi_index
    try:
        yield
    finally:
        NumPyBackend.ravel_multi_index = original


def _scene(dim: int, resolution: int):
    """Domain size, grid cell counts, liquid box and particles per cell of our dam break."""
    if dim == 2:
        size = (2.0, 1.0)
        box = ((0.0, 0.0), (0.6, 0.6))
        ppc = 4
    elif dim == 3:
        size = (2.0, 1.0, 1.0)
        box = ((0.0, 0.0, 0.0), (0.6, 0.6, 1.0))
        ppc = 8
    else:
        raise ValueError(f"dim must be 2 or 3, got {dim}")
    dx = size[0] / resolution
    cells = [int(round(s / dx)) for s in size]
    return size, cells, dx, box, ppc


def _build(dim: int, resolution: int):
    """Return (step_fn, initial_particles, cells) for the scene, all in PhiFlow objects."""
    from phi.torch import TORCH
    from phi.torch.flow import (Box, CenteredGrid, StaggeredGrid, advect, extrapolation, field,
                                fluid, math, resample, vec)
    from phi.field._point_cloud import distribute_points

    math.use(TORCH)  # default backend for new tensors: torch (CPU)
    math.seed(0)  # reproducible particle jitter

    size, cells, dx, box, ppc = _scene(dim, resolution)
    names = "xyz"[:dim]
    res = {n: c for n, c in zip(names, cells)}
    bounds = Box(**{n: s for n, s in zip(names, size)})
    liquid = Box(**{n: (lo, hi) for n, lo, hi in zip(names, box[0], box[1])})
    gravity = vec(**{n: (-GRAVITY if n == "y" else 0.0) for n in names})
    # Closed walls. PhiFlow 3.4 cannot take a normal/tangential (free-slip) extrapolation
    # here (``divergence`` -> ``bake_extrapolation`` slices it by vector component and
    # asserts), so, as in PhiFlow's demo, the velocity extrapolation is 0: normal wall
    # velocity 0, and the pressure gets zero-gradient walls. Tangential ghost values are
    # 0 too, which only matters for particles within half a cell of a wall (there the
    # sampled tangential velocity is blended towards 0: slight drag). Cost per step is
    # the same either way, which is all this baseline measures.
    walls = extrapolation.ZERO
    separation = 0.5 * dx

    particles = distribute_points(liquid, points_per_cell=ppc, bounds=bounds, **res) * ((0.0,) * dim)

    def step(particles, dt=DT):
        # --- grid: scatter particle velocity, fill empty faces, occupancy mask ---
        grid_v = prev_grid_v = field.finite_fill(
            resample(particles, StaggeredGrid(0, walls, bounds, **res), scatter=True,
                     outside_handling="clamp"))
        occupied = resample(field.mask(particles),
                            CenteredGrid(0, grid_v.extrapolation.spatial_gradient(), grid_v.bounds,
                                         grid_v.resolution),
                            scatter=True, outside_handling="clamp")
        # --- forces + pressure projection (PhiFlow's default Solve) ---
        grid_v, pressure = fluid.make_incompressible(grid_v + gravity * dt, (), active=occupied)
        # --- particles: FLIP update, RK4 advection, keep inside the box ---
        particles += resample(grid_v - prev_grid_v, to=particles)
        particles = advect.points(particles, grid_v, dt, advect.finite_rk4)
        particles = fluid.boundary_push(particles, [~bounds], separation=separation)
        return particles, pressure

    return step, particles, cells


def time_phiflow_flip(dim: int, resolution: int, steps: int = 5, warmup: int = 1) -> dict:
    """Time PhiFlow's FLIP step (torch, eager, CPU) on our dam break.

    ``resolution`` is the cell count along x (2D 128 -> 128x64; 3D 64 -> 64x32x32).
    ``warmup`` untimed steps run first; then ``steps`` steps are timed one after another.
    Returns ``{"seconds_per_step", "particles", "cells", "steps", "phiflow_version"}``.
    """
    if steps < 1:
        raise ValueError("steps must be >= 1")
    with warnings.catch_warnings(), _int32_index_overflow_fix():
        # PhiFlow/torch emit beta-sparse and bool-padding fallback warnings every run.
        warnings.simplefilter("ignore")
        step, particles, cells = _build(dim, resolution)
        n_particles = int(particles.geometry.center.shape.non_channel.volume)

        for _ in range(max(0, warmup)):
            particles, _ = step(particles)

        t0 = time.perf_counter()
        for _ in range(steps):
            particles, pressure = step(particles)
        # CPU torch is synchronous; touching the result still makes sure nothing is pending.
        float(pressure.values.max)
        elapsed = time.perf_counter() - t0

    return {
        "seconds_per_step": elapsed / steps,
        "particles": n_particles,
        "cells": list(cells),
        "steps": steps,
        "phiflow_version": _phiflow_version(),
    }


if __name__ == "__main__":
    if not available():
        print(json.dumps({"error": "phiflow with torch backend not importable"}))
        raise SystemExit(1)
    results = {
        "2d_128": time_phiflow_flip(2, 128, steps=5, warmup=1),
        "3d_64": time_phiflow_flip(3, 64, steps=3, warmup=1),
    }
    print(json.dumps(results, indent=2))
