"""Keyframe-solve benchmark (§4, Table 1): a 3D edit with ~600 control samples and 10 bases.

The frame is a resting 3D tank; the subsets and distance fields come from
all its particles, the preview set is its §6 downsampling (one particle per
coarse cell, ~64:1 as in the paper's Table 1). The controls are ~600 samples
of a raised surface patch (what an extruded 3D stroke gives). Timed in the
same run:

- our solve: dense LM with the analytic tangent-linear Jacobian;
- the baseline: ``scipy.optimize.least_squares`` (trust-region reflective,
  2-point finite-difference Jacobian) on the *same* residual function and
  start, run for a few iterations (each costs 1 + n residual evaluations,
  which its ``max_nfev`` does not count); its time per iteration times our
  iteration count is the time it would need for the same solve;
- solve time on the full frame and on a random tenth of it (it should not
  depend on the particle count), and post-warp time on the preview, the
  tenth and the full frame;
- the full frame's post-warp through the node map (``deform.map_warp``)
  against RK4 of every particle, with the distance between the two, and
  against the warp before issue 12 (RK4 of every particle on the eager torch
  interpolation, sim/native.py switched off).

Writes bench/results/edit.json. Usage: python bench/edit_bench.py [--repeats 3]
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from liquidctl.basis import BasisField  # noqa: E402
from liquidctl.controls import Control, basis_centres, neighbour_laplacian  # noqa: E402
from liquidctl.deform import integrate, jacobian_volume_change, map_warp, warp_velocity  # noqa: E402
from liquidctl.keyframe import EditParams, initial_theta, solve_controls, warp  # noqa: E402
from liquidctl.objective import make_residual  # noqa: E402
from liquidctl.preprocess import downsample, preprocess  # noqa: E402
from sim import native  # noqa: E402
from sim.sequence import atomic_write_json  # noqa: E402
from sim.scene import load_scene, seed_particles  # noqa: E402


def patch_controls(h: float, n_side=(30, 20)):
    """~600 samples of a bump-shaped surface patch above the tank (cells)."""
    u = torch.linspace(0.3, 0.7, n_side[0], dtype=torch.float64)
    w = torch.linspace(0.4, 0.6, n_side[1], dtype=torch.float64)
    U, W = torch.meshgrid(u, w, indexing="ij")
    Y = 0.4 + 4 * h * torch.sin(torch.pi * (U - 0.3) / 0.4) * torch.cos(torch.pi * (W - 0.5) / 0.4)
    pts = torch.stack([U, Y, W], -1).reshape(-1, 3) / h
    return Control("stroke", pts, target="free_surface", laplacian=neighbour_laplacian(pts, 2.0))


def near_solid_jet(repeats: int) -> dict:
    """The keyframe solve's Jacobian (``BasisField.jet_blocks``) at points whose difference points lie
    near solids, against ``jet_reference``, on the washer's CSG solids (agitator, partition, tubs) at
    its preview grid: 240 points in a band of 0–3 cells around them, 10 bases near the partition,
    float32 as the solver runs; interleaved, best of ``repeats`` + 2."""
    scene = load_scene("washer").with_resolution(60)
    model = scene.model().at(20 / scene.fps)
    field = BasisField(model.solids, model.grid.dx, 3, EditParams().f0, EditParams().epsilon)
    g = torch.Generator().manual_seed(0)
    size = torch.tensor(model.grid.shape, dtype=torch.float64)
    cand = 1 + torch.rand(20000, 3, dtype=torch.float64, generator=g) * (size - 2)
    dist = model.solids.sdf(cand * model.grid.dx) / model.grid.dx
    x = cand[(dist > 0) & (dist < 3)][:240]
    theta = torch.randn(10, 10, dtype=torch.float64, generator=g) * 0.5
    theta[:, :3] = x[torch.randperm(x.shape[0], generator=g)[:10]]
    x, theta = x.float(), theta.float()
    fast_ms, ref_ms = [], []
    for _ in range(repeats + 2):
        t0 = time.perf_counter()
        fast = field.jet(x, theta)
        fast_ms.append((time.perf_counter() - t0) * 1e3)
        t0 = time.perf_counter()
        ref = field.jet_reference(x, theta)
        ref_ms.append((time.perf_counter() - t0) * 1e3)
    diff = max(float((a - b).abs().max() / b.abs().max()) for a, b in zip(fast, ref))
    near = field.near_solid(field._offsets(x)).view(x.shape[0], -1).any(1)
    return {"points": int(x.shape[0]), "points_near": int(near.sum()), "bases": int(theta.shape[0]),
            "fast_ms": min(fast_ms), "reference_ms": min(ref_ms), "speedup": min(ref_ms) / min(fast_ms),
            "max_relative_difference": diff}


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--resolution", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--baseline-iterations", type=int, default=3)
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "edit.json"))
    args = ap.parse_args(argv)
    from scipy.optimize import least_squares

    scene = load_scene("tank3d").with_resolution(args.resolution)
    model = scene.model()
    full = seed_particles(scene).x
    tenth = full[torch.randperm(full.shape[0], generator=torch.Generator().manual_seed(0))[: full.shape[0] // 10]]
    t0 = time.perf_counter()
    frame = preprocess(model, full)
    preprocess_ms = (time.perf_counter() - t0) * 1e3
    frame_tenth = preprocess(model, tenth)
    small = downsample(model, full, frame.phi, factor=2)
    ctl = patch_controls(scene.dx)
    params = EditParams()

    # the solve against the path before issue 12 (reference Jacobian, per-iteration diagonal
    # scaling), interleaved so the shared machine's load moves both alike
    solves, refs = [], []
    for _ in range(args.repeats):
        theta, rep = solve_controls(model, frame, [ctl], params)
        solves.append(rep)
        theta_ref, rep_ref = solve_controls(model, frame, [ctl], params, reference=True)
        refs.append(rep_ref)
    med = statistics.median(r.solve_ms for r in solves)
    med_ref = statistics.median(r.solve_ms for r in refs)
    reach = [r.ms_to_reach(ref.objective_after) for r, ref in zip(solves, refs)]
    to_ref = statistics.median(reach) if None not in reach else None
    rep, rep_ref = solves[0], refs[0]
    fun32 = make_residual(BasisField(model.solids, model.grid.dx, 3, params.f0, params.epsilon),
                          {k: v.float() for k, v in frame.distance.items()},
                          [Control(ctl.kind, ctl.points.float(), ctl.target, laplacian=ctl.laplacian.float())],
                          params.n_a, params.w_r, params.w_l, params.w_a)

    def rms_cells(th):
        """RMS over the control samples of φ_X(D⁻¹(L_i)), the stroke's distance to the surface (cells)."""
        return float(fun32(th.float(), False)[0][:ctl.points.shape[0]].pow(2).mean().sqrt())
    _, rep_tenth = solve_controls(model, frame_tenth, [ctl], params)

    def timed_warp(x):
        t0 = time.perf_counter()
        warp(model, params, theta, x)
        return (time.perf_counter() - t0) * 1e3

    warps = {name: statistics.median(timed_warp(x) for _ in range(2))
             for name, x in (("preview", small), ("tenth", tenth), ("full", full))}

    # the full frame's warp through the node map against RK4 of every particle (the reference path)
    field = BasisField(model.solids, model.grid.dx, 3, params.f0, params.epsilon)
    u = warp_velocity(field, theta, model.grid, full.dtype)
    # and against the warp before issue 12: RK4 of every particle on the eager torch interpolation
    rk4_ms, map_ms, eager_ms = [], [], []
    for _ in range(3):                       # interleaved, best of 3: the machine's load moves all alike
        t0 = time.perf_counter()
        y_rk4 = integrate(u, full, params.warp_steps, model.grid)
        rk4_ms.append((time.perf_counter() - t0) * 1e3)
        t0 = time.perf_counter()
        y_map = map_warp(u, full, params.warp_steps, model.grid)
        map_ms.append((time.perf_counter() - t0) * 1e3)
        t0 = time.perf_counter()
        with native.disabled():
            y_eager = integrate(u, full, params.warp_steps, model.grid)
        eager_ms.append((time.perf_counter() - t0) * 1e3)
    gap = (y_map - y_rk4).norm(dim=1) / model.grid.dx
    gap_eager = (y_map - y_eager).norm(dim=1) / model.grid.dx
    warp_map = {"rk4_ms": min(rk4_ms), "map_ms": min(map_ms), "speedup": min(rk4_ms) / min(map_ms),
                "rk4_ms_all": rk4_ms, "map_ms_all": map_ms,
                "rk4_eager_ms": min(eager_ms), "rk4_eager_ms_all": eager_ms,
                "speedup_vs_eager_rk4": min(eager_ms) / min(map_ms),
                "max_cells_from_eager_rk4": float(gap_eager.max()),
                "max_cells_from_rk4": float(gap.max()), "rms_cells_from_rk4": float(gap.pow(2).mean().sqrt()),
                "max_displacement_cells": float(((y_rk4 - full).norm(dim=1) / model.grid.dx).max()),
                "volume_change_rk4": jacobian_volume_change(u, full, params.warp_steps, model.grid)}

    near_solids = near_solid_jet(args.repeats)

    # lifting a screen stroke (§4) on the same frame: ray scene once per frame, then per stroke
    from liquidctl.lift import lift_stroke, ray_scene
    from liquidctl.camera import Camera, project
    cam = Camera(eye=(0.5, 0.9, 2.4), target=(0.5, 0.4, 0.5), up=(0.0, 1.0, 0.0), fov_deg=40.0, width=960, height=540)
    t = torch.linspace(0.3, 0.7, 40, dtype=torch.float64)
    curve = torch.stack([t, 0.4 + 4 * scene.dx * torch.sin(torch.pi * (t - 0.3) / 0.4), torch.full_like(t, 0.5)], 1)
    pixels = project(cam, curve.numpy())
    t0 = time.perf_counter()
    rs = ray_scene(model, frame)
    ray_scene_ms = (time.perf_counter() - t0) * 1e3
    lifts = []
    for _ in range(3):
        t0 = time.perf_counter()
        lifted = lift_stroke(cam, pixels, model, frame, "free_surface", params.width, params.depth_alpha, scene=rs)
        lifts.append((time.perf_counter() - t0) * 1e3)
    lift_ms = statistics.median(lifts)

    # baseline: scipy least_squares, finite-difference Jacobian, same residual
    fun = make_residual(field, {k: v.double() for k, v in frame.distance.items()}, [ctl],
                        params.n_a, params.w_r, params.w_l, params.w_a)
    theta0 = initial_theta(basis_centres([ctl], params.n_bases), 3)
    shape = theta0.shape
    n = theta0.numel()
    calls = {"n": 0}

    def resid(p):
        calls["n"] += 1
        return fun(torch.from_numpy(p).view(shape), False)[0].numpy()

    t0 = time.perf_counter()
    ls = least_squares(resid, theta0.reshape(-1).numpy(), jac="2-point", method="trf",
                       max_nfev=args.baseline_iterations, x_scale="jac")
    scipy_s = time.perf_counter() - t0
    scipy_iters = ls.njev
    scipy_obj = float((ls.fun ** 2).sum())
    ours_per_iter = med / max(1, rep.iterations)
    scipy_per_iter = scipy_s * 1e3 / max(1, scipy_iters)
    result = {
        "grid": list(scene.shape), "particles_full": int(full.shape[0]), "particles_preview": int(small.shape[0]),
        "particles_tenth": int(tenth.shape[0]), "preprocess_ms_full": preprocess_ms,
        "control_samples": int(ctl.points.shape[0]), "bases": params.n_bases, "parameters": n,
        "torch_threads": torch.get_num_threads(), "load_average": os.getloadavg(),
        "reference_solve": {"solve_ms_median": med_ref, "solve_ms_all": [r.solve_ms for r in refs],
                            "iterations": rep_ref.iterations, "rejected_steps": rep_ref.rejected,
                            "objective_after": rep_ref.objective_after, "gradient_norm": rep_ref.gradient_norm,
                            "status": rep_ref.status, "rms_control_residual_cells": rms_cells(theta_ref)},
        "solve_speedup_over_reference": med_ref / med,
        # ours' time until its objective first fell to the reference's final one (median over the repeats)
        "ms_to_reference_objective": to_ref,
        "speedup_to_reference_objective": med_ref / to_ref if to_ref else None,
        "ours": {"solve_ms_median": med, "solve_ms_all": [r.solve_ms for r in solves],
                 "iterations": rep.iterations, "rejected_steps": rep.rejected, "ms_per_iteration": ours_per_iter,
                 "objective_before": rep.objective_before, "objective_after": rep.objective_after,
                 "gradient_norm": rep.gradient_norm, "status": rep.status,
                 "rms_control_residual_cells": rms_cells(theta),
                 "warp_ms": warps, "warp_map": warp_map, "solve_ms_tenth_frame": rep_tenth.solve_ms,
                 "lift_ms_per_stroke": lift_ms, "ray_scene_ms_per_frame": ray_scene_ms,
                 "lifted_control_samples": int(lifted.points.shape[0])},
        "scipy_least_squares_fd": {"seconds": scipy_s, "iterations": scipy_iters, "ms_per_iteration": scipy_per_iter,
                                   "objective_after": scipy_obj, "residual_evaluations": calls["n"]},
        "near_solid_jet": near_solids,
        "speedup_per_iteration": scipy_per_iter / ours_per_iter,
        "scipy_ms_for_our_iterations": scipy_per_iter * rep.iterations,
    }
    print(f"3D edit: grid {'x'.join(map(str, scene.shape))}, {full.shape[0]} particles (preview {small.shape[0]}), "
          f"{ctl.points.shape[0]} control samples, {params.n_bases} bases ({n} parameters)")
    print(f"  ours : solve {med:.0f} ms median, {rep.iterations} LM iterations ({ours_per_iter:.1f} ms/iteration), "
          f"objective {rep.objective_before:.1f} -> {rep.objective_after:.2f}, |grad| {rep.gradient_norm:.2e} ({rep.status})")
    print(f"  RMS control residual {result['ours']['rms_control_residual_cells']:.2f} cells; "
          f"reference (before issue 12): {med_ref:.0f} ms, {rep_ref.iterations} iterations, objective -> "
          f"{rep_ref.objective_after:.2f}, RMS {result['reference_solve']['rms_control_residual_cells']:.2f} cells "
          f"({rep_ref.status}); speed-up {med_ref / med:.1f}x "
          f"({torch.get_num_threads()} threads, load {os.getloadavg()[0]:.1f})")
    print("  ours reached the reference's final objective in " +
          (f"{to_ref:.0f} ms: {med_ref / to_ref:.1f}x" if to_ref else "- (never)"))
    print(f"  scipy least_squares (FD Jacobian): {scipy_iters} iterations in {scipy_s:.1f} s "
          f"({scipy_per_iter:.0f} ms/iteration, objective -> {scipy_obj:.2f}); "
          f"{rep.iterations} iterations would take {scipy_per_iter * rep.iterations / 1e3:.0f} s")
    print(f"  speed-up per iteration {result['speedup_per_iteration']:.0f}x")
    print(f"  solve with {full.shape[0]} particles {med:.0f} ms, with {tenth.shape[0]} {rep_tenth.solve_ms:.0f} ms; "
          f"preprocess (full frame) {preprocess_ms:.0f} ms")
    print(f"  lifting a 40-pixel screen stroke: {lift_ms:.0f} ms per stroke (+{ray_scene_ms:.0f} ms ray scene per frame), "
          f"{lifted.points.shape[0]} control samples")
    print(f"  post-warp: preview {small.shape[0]}: {warps['preview']:.0f} ms, {tenth.shape[0]}: {warps['tenth']:.0f} ms, "
          f"{full.shape[0]}: {warps['full']:.0f} ms")
    print(f"  full-frame warp: node map {warp_map['map_ms']:.0f} ms vs RK4 of every particle {warp_map['rk4_ms']:.0f} ms "
          f"({warp_map['speedup']:.1f}x); distance to RK4 max {warp_map['max_cells_from_rk4']:.1e} cells, "
          f"rms {warp_map['rms_cells_from_rk4']:.1e} (displacements up to {warp_map['max_displacement_cells']:.1f} cells)")
    print(f"  vs the pre-issue-12 warp (RK4 of every particle, eager torch): {warp_map['rk4_eager_ms']:.0f} ms "
          f"({warp_map['speedup_vs_eager_rk4']:.1f}x), map within {warp_map['max_cells_from_eager_rk4']:.1e} cells of it")
    print(f"  Jacobian near solids (washer's CSG, {near_solids['points']} points, {near_solids['bases']} bases): "
          f"{near_solids['fast_ms']:.1f} ms vs {near_solids['reference_ms']:.1f} ms reference "
          f"({near_solids['speedup']:.1f}x), largest difference {near_solids['max_relative_difference']:.1e} relative")
    atomic_write_json(Path(args.out), result)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
