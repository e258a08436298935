"""Large-grid benchmark: the parts of a sub-step that scaled with the grid rather than the liquid, as
they are now (session 21) against the same work over the whole grid, timed in the same run.

At the paper's grids the liquid fills a few per cent of the cells (the waterfall: 15M cells). Timed,
median over ``--repeat``, each checked bit for bit against its baseline:

- ``pose_kept``: ``sim.flip.Model.at`` at a new sub-step's time, as the simulator calls it (static
  obstacles' cell fields and sources' cells kept per grid; static solids with the same sources
  running share one boundary; a static obstacle's distance at every face centre, for the closed
  faces' velocity among moving ones); ``pose_afresh``, the baseline: the model built at that pose
  from solids and sources that keep nothing (``Solids(keep=False)``: what every pose cost before);
- ``weights_box``: ``sim.pressure.face_weights`` of the scene's seeded liquid, on the fluid's bounding
  box; ``weights_whole``, the baseline: the same formula over every cell;
- ``step_window`` (session 22): one ``sim.flip.step`` of the seeded liquid, its grid work on the
  particles' window (sim/window.py); ``step_whole``, the baseline: the same sub-step on the whole grid
  (``sim.window.disabled``). Skipped (null) where the window would hold more than
  ``sim.window.MAX_FRACTION`` of the cells: the simulator then takes the whole grid itself;
- ``band_box`` (session 22): ``sim.levelset.band_levelset`` of the seeded liquid with the editor's
  8-cell band (an edit's target level set, every guided frame), on the particles' box;
  ``band_whole``, the baseline: the particle level set and its redistancing on every cell.

- session 28's sub-step work against the code it replaced, or for the extrapolation the eager torch
  path (session 27's kernel is gone: the README gives a script's comparison) (``PAIRS``; ``K_now`` / ``K_before``):
  ``p2g`` (the face means divided in the splat kernel / by torch.where over its sums), ``levelset``
  (the linear particle level set finished on the cells particles reach / on every cell), ``fill``
  (``fill_enclosed_air`` compiled / eager), ``redistance`` (8 Jacobi sweeps of the seeded liquid's level
  set on the cells that can change / on every cell; bench/baselines.py keeps the code replaced) and
  ``extrapolate`` (the 3-layer extrapolation of (3, *face
  shape) stacks compiled in place / eager, which copies them and tests every face every layer), all on
  the seeded liquid over the whole grid.

(Tried and not kept: the velocity extrapolation on the valid faces' reach only, 723 against 743 ms
at the paper's waterfall grid: its cost is allocating and writing the whole face grids, which a crop
does as well. Session 28's kernel writes them in place instead.)

Writes bench/results/large_grid.json. Usage: python bench/large_grid_bench.py [--scene waterfall]
[--resolution R] [--repeat 3] [--threads 2]; no ``--resolution``: the scene's own (the paper's) grid.
"""
from __future__ import annotations

import math
import statistics
import sys
from dataclasses import replace
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from baselines import dense_redistance, levelset_whole, p2g_where  # noqa: E402
from pose_bench import _ms, scene_args, write_result  # noqa: E402
from sim import native, window  # noqa: E402
from sim.extrapolate import extrapolate_faces  # noqa: E402
from sim.flip import _speed, cfl_dt, step  # noqa: E402
from sim.sources import emit  # noqa: E402
from sim.levelset import band_levelset, fill_enclosed_air, redistance, particle_levelset  # noqa: E402
from sim.pressure import _inner_weights, face_weights  # noqa: E402
from sim.scene import seed_particles  # noqa: E402
from sim.solids import Solids  # noqa: E402
from sim.transfer import p2g  # noqa: E402


def afresh(model, t: float):
    """The baseline: ``model`` at time t built from solids and sources that keep nothing."""
    solids = Solids(model.solids.shapes, model.solids.size, model.solids.alpha, model.solids.motions, t,
                    keep=False)
    return replace(model, solids=solids, sources=tuple(replace(s) for s in model.sources), t=t)


def same_boundary(a, b) -> bool:
    faces = a.face_velocity is None and b.face_velocity is None or (
        a.face_velocity is not None and b.face_velocity is not None
        and all(torch.equal(x, y) for x, y in zip(a.face_velocity, b.face_velocity)))
    return torch.equal(a.solid_cells, b.solid_cells) and faces and all(
        torch.equal(x, y) for x, y in zip(a.closed_faces, b.closed_faces))


def whole_grid_weights(grid, phi, solid) -> list[torch.Tensor]:
    """The baseline: the face weights' formula over every cell."""
    fluid = (phi < 0) & ~solid
    out = []
    for a in range(grid.dim):
        wa = torch.zeros(grid.face_shape(a), dtype=phi.dtype)
        wa.narrow(a, 1, grid.shape[a] - 1).copy_(_inner_weights(phi, fluid, solid, a))
        out.append(wa)
    return out


#: Session 28's cases: what each times (``K_now`` against ``K_before``).
PAIRS = {"p2g": "p2g's face means, divided in the splat kernel (before: torch.where over the sums)",
         "levelset": "the linear particle level set finished on the cells particles reach (before: every cell)",
         "fill": "fill_enclosed_air compiled (before: eager)",
         "redistance": "8 sweeps of redistance on the cells that can change (before: every cell, every sweep)",
         "extrapolate": "the 3-layer extrapolation of 3 face stacks (built in both), compiled in place (before: eager)"}


def eager(fn, *args):
    """``fn(*args)`` on the torch path (``sim.native.disabled``)."""
    with native.disabled():
        return fn(*args)


def pair(times: dict, repeat: int, key: str, now, before) -> None:
    """Time ``now()`` and ``before()`` ``repeat`` times each into times[key_now], times[key_before];
    exit when their results (tensors or lists of them) differ by a bit."""
    times[key + "_now"], times[key + "_before"] = [], []
    for _ in range(repeat):
        ms, a = _ms(now)
        times[key + "_now"].append(ms)
        ms, b = _ms(before)
        times[key + "_before"].append(ms)
        a, b = (a, b) if isinstance(a, list) else ([a], [b])
        if len(a) != len(b) or not all(torch.equal(p, q) for p, q in zip(a, b)):
            raise SystemExit(f"{key}: the new code's result differs from the code it replaced")


def main(argv=None) -> dict:
    ap, args, scene, model = scene_args(argv, "large_grid_bench.py", __doc__, "waterfall",
                                        "bench/results/large_grid.json")
    if not model.time_dependent:
        ap.error(f"--scene: {args.scene} has neither moving solids nor sources: it is posed once")
    model.at(0.05)                                  # the first pose fills what is kept
    times = {"pose_kept": [], "pose_afresh": [], "weights_box": [], "weights_whole": []}
    for i in range(args.repeat):
        t = 0.1 + 0.0137 * i                       # a new pose each time (Model.at keeps the last few)
        ms, kept = _ms(lambda: model.at(t))
        times["pose_kept"].append(ms)
        ms, fresh = _ms(lambda: afresh(model, t))
        times["pose_afresh"].append(ms)
        if not same_boundary(kept, fresh):
            raise SystemExit("the pose built from kept fields differs from the one built afresh")
    seeded = seed_particles(scene)
    x = seeded.x
    phi, weights = particle_levelset(model.grid, x, kernel="linear", return_weights=True)
    phi = fill_enclosed_air(phi, weights, model.solid_cells, model.params.rest_particles_per_cell())
    for _ in range(args.repeat):
        ms, (fluid, w_box) = _ms(lambda: face_weights(model.grid, phi, model.solid_cells))
        times["weights_box"].append(ms)
        ms, whole = _ms(lambda: whole_grid_weights(model.grid, phi, model.solid_cells))
        times["weights_whole"].append(ms)
        if not all(torch.equal(a, b) for a, b in zip(w_box, whole)):
            raise SystemExit("the fluid box's face weights differ from the whole grid's")
    state = emit(model, seeded) if model.sources else seeded            # what step sees
    dt = cfl_dt(model, _speed(model, state), 1 / scene.fps)
    win = window.liquid_window(model.grid, state.x, window.margin_cells(model.params.layers(),
                                                                        model.params.cfl))
    if win is not None:
        times["step_window"], times["step_whole"] = [], []
        step(state, model, dt)                     # the poses of the sub-step, built once
        for _ in range(args.repeat):
            ms, (a, _) = _ms(lambda: step(state, model, dt))
            times["step_window"].append(ms)
            with window.disabled():
                ms, (b, _) = _ms(lambda: step(state, model, dt))
            times["step_whole"].append(ms)
            if not (torch.equal(a.x, b.x) and torch.equal(a.v, b.v)):
                raise SystemExit("the sub-step on the window differs from the whole grid's")
    times["band_box"], times["band_whole"] = [], []
    for _ in range(args.repeat):
        ms, banded = _ms(lambda: band_levelset(model.grid, x, 8))
        times["band_box"].append(ms)
        ms, whole = _ms(lambda: redistance(particle_levelset(model.grid, x), model.grid.dx, 8))
        times["band_whole"].append(ms)
        if not torch.equal(banded, whole):
            raise SystemExit("the banded level set on the particles' box differs from the whole grid's")
    # session 28's compiled or narrowed sub-step work, each against the code it replaced
    v = torch.cos(7 * x)                                 # a velocity that varies across the liquid
    u, wsum = p2g(model.grid, x, v)
    valid = [w > 0 for w in wsum]
    pair(times, args.repeat, "p2g", lambda: p2g(model.grid, x, v)[0], lambda: p2g_where(model.grid, x, v))
    pair(times, args.repeat, "levelset", lambda: particle_levelset(model.grid, x, kernel="linear"),
         lambda: levelset_whole(model.grid, x))
    lin, w_cells = particle_levelset(model.grid, x, kernel="linear", return_weights=True)
    full = model.params.rest_particles_per_cell()
    pair(times, args.repeat, "fill", lambda: fill_enclosed_air(lin, w_cells, model.solid_cells, full),
         lambda: eager(fill_enclosed_air, lin, w_cells, model.solid_cells, full))
    quad = particle_levelset(model.grid, x)
    pair(times, args.repeat, "redistance", lambda: redistance(quad, model.grid.dx, 8),
         lambda: dense_redistance(quad, model.grid.dx, 8))
    pair(times, args.repeat, "extrapolate",
         lambda: extrapolate_faces([torch.stack([ua, 2 * ua, -ua]) for ua in u], valid, 3, in_place=True),
         lambda: eager(extrapolate_faces, [torch.stack([ua, 2 * ua, -ua]) for ua in u], valid, 3))
    med = {k: statistics.median(v) for k, v in times.items()}
    result = {"scene": args.scene, "grid": list(scene.shape), "cells": int(fluid.numel()),
              "fluid_cells": int(fluid.sum()), "particles": len(x), "threads": args.threads,
              "repeat": args.repeat, "ms": times, "median_ms": med,
              "pose_afresh_over_kept": med["pose_afresh"] / med["pose_kept"],
              "weights_whole_over_box": med["weights_whole"] / med["weights_box"],
              "window": None if win is None else {"lo": list(win.lo), "hi": list(win.hi)},
              "step_whole_over_window": med["step_whole"] / med["step_window"] if win is not None else None,
              "band_whole_over_box": med["band_whole"] / med["band_box"],
              **{f"{k}_before_over_now": med[f"{k}_before"] / med[f"{k}_now"] for k in PAIRS}}
    print(f"{args.scene} {'x'.join(map(str, scene.shape))}: a pose {med['pose_kept']:.0f} ms with its static parts "
          f"kept, {med['pose_afresh']:.0f} ms afresh ({result['pose_afresh_over_kept']:.1f}x), bit for bit the same")
    print(f"face weights of {result['fluid_cells']} fluid cells: {med['weights_box']:.0f} ms on their box, "
          f"{med['weights_whole']:.0f} ms on all {result['cells']} cells ({result['weights_whole_over_box']:.1f}x), "
          "bit for bit the same")
    if win is None:
        print("a sub-step: the liquid's window holds most of the grid, which the simulator then takes whole")
    else:
        frac = math.prod(win.shape) / result["cells"]
        print(f"a sub-step of {len(x)} particles: {med['step_window']:.0f} ms on their window ({frac:.0%} of the "
              f"cells), {med['step_whole']:.0f} ms on the whole grid ({result['step_whole_over_window']:.1f}x), "
              "bit for bit the same")
    print(f"an 8-cell band level set: {med['band_box']:.0f} ms on the particles' box, {med['band_whole']:.0f} ms on "
          f"the whole grid ({result['band_whole_over_box']:.1f}x), bit for bit the same")
    for k, what in PAIRS.items():
        print(f"{what}: {med[k + '_now']:.0f} ms, {med[k + '_before']:.0f} ms before "
              f"({result[k + '_before_over_now']:.1f}x), bit for bit the same")
    return write_result(args.out, result)


if __name__ == "__main__":
    main()
