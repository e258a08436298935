"""Dam-break validation: our surge front against Martin & Moyce (1952), the square column (n² = 2).

A column a wide and 2a high (n² a, n² = 2) stands against the left wall of a
tank and is released at t = 0. Martin & Moyce report the surge front z (from
the wall behind the column, so z/a = 1 at release) against T = t·sqrt(2g/a).

Reference data (typed in; the 1952 paper itself was not reachable here):

- ``TABLE2``: J. C. Martin and W. J. Moyce, "Part IV. An experimental study
  of the collapse of liquid columns on a rigid horizontal plane", Phil.
  Trans. R. Soc. Lond. A 244 (1952) 312–324, doi:10.1098/rsta.1952.0006,
  Table 2 (n² = 2, a = 2¼ in), as the Ocellaris CFD code quotes it
  (TormodLandet/Ocellaris, scripts/plot_dam_break.py, "Data from Martin and
  Moyce (1952), Table 2 and 6").
- ``FIG3``: the same paper's Figure 3, n² = 2, a = 2¼ in, digitised by PySPH
  (pypr/pysph, pysph/examples/db_exp_data.py, ``mm_data_2``); the first
  points, T ≤ 3.4. Cross-check: interpolated at Table 2's times it differs
  from Table 2 by at most 0.10 in z/a (see :func:`cross_check`).

Two front rules, both recorded:

- ``particles`` (the main figure): the 99.5th percentile of the particles'
  x, plus half a particle spacing. It is a mass fraction (0.5 % of the water
  lies beyond it), so it converges with resolution, ignores stray particles,
  and ignores the sub-cell wedge of film that an inviscid solver's surge tip
  ends in (at 32 cells the last ~4 cells of the tip, 1–2 cells thick), which
  the real surge, blunted by floor friction and surface tension, does not
  have. It is also the rule that reproduces issue 10's figures (ours ~6–7 %,
  PhiFlow's 3–4 % at 16–32 cells).
- ``levelset``: the zero crossing of the particle level set (quadratic
  kernel, the project's measuring level set) along the floor row of cells,
  interpolated between cell centres: the geometric tip of that wedge.

With ``--phiflow`` PhiFlow's own FLIP recipe (bench/phiflow_baseline.py) runs
the same column and is measured by the same rules.

Usage: python bench/dambreak_bench.py [--cells 16 32 64] [--phiflow [--phiflow-cfl C]] [--nearest-scatter]
                                      [--out bench/results/dambreak.json] [--set key=value ...]
``--set`` overrides a :class:`sim.flip.Params` field (e.g. ``--set flip_ratio=0.9``) to measure a hypothesis.
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import fields, replace
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sim.flip import Params, advance_to  # noqa: E402
from sim.levelset import particle_levelset  # noqa: E402
from sim.scene import parse_scene, seed_particles  # noqa: E402
from sim.transfer import face_offset  # noqa: E402

G = 9.81
#: Martin & Moyce (1952) Table 2, n² = 2, a = 2¼ in: T = t·sqrt(2g/a), Z = z/a (source in the module docstring).
TABLE2_T = (0.41, 0.84, 1.19, 1.43, 1.63, 1.83, 1.98, 2.20, 2.32, 2.51, 2.65, 2.83, 2.98, 3.11, 3.33)
TABLE2_Z = (1.11, 1.22, 1.44, 1.67, 1.89, 2.11, 2.33, 2.56, 2.78, 3.00, 3.22, 3.44, 3.67, 3.89, 4.11)
#: Martin & Moyce (1952) Fig. 3, n² = 2, a = 2¼ in, as digitised by PySPH (source in the module docstring).
FIG3_T = (0.832, 1.219, 1.997, 2.547, 3.345)
FIG3_Z = (1.217, 1.474, 2.292, 2.995, 4.134)


def cross_check() -> float:
    """Largest |Z_fig3 − Z_table2| at Table 2's times inside Fig. 3's range (linear interpolation)."""
    t = np.array(TABLE2_T)
    inside = (t >= FIG3_T[0]) & (t <= FIG3_T[-1])
    return float(np.abs(np.interp(t[inside], FIG3_T, FIG3_Z) - np.array(TABLE2_Z)[inside]).max())


def dam_scene(cells: int, a: float = 0.25, width: float = 5.0, height: float = 2.5, **params):
    """The square-column scene: dx = a/cells, tank width·a × height·a, column a × 2a at the left wall."""
    raw = {"dim": 2, "size": [width * a, height * a], "dx": a / cells, "fps": 60, "frames": 1,
           "gravity": [0.0, -G], "particles_per_cell": 4, "name": "martin_moyce",
           "liquid": [{"box": {"min": [0.0, 0.0], "max": [a, 2 * a]}}]}
    scene = parse_scene(raw, "martin_moyce")
    if params:                                 # a hypothesis under test: any sim.flip.Params field
        scene.params = replace(scene.params, **params)
    return scene


def front_levelset(grid, x: torch.Tensor) -> float:
    """x (m) where the liquid's level set crosses zero along the floor row of cells (the foremost crossing)."""
    phi = particle_levelset(grid, x, kernel="quadratic")[:, 0]
    inside = (phi < 0).nonzero()
    if inside.numel() == 0:
        return 0.0
    i = int(inside.max())
    dx = grid.dx
    if i + 1 >= phi.shape[0]:
        return grid.size[0]
    p0, p1 = float(phi[i]), float(phi[i + 1])
    return (i + 0.5) * dx + dx * p0 / (p0 - p1)


def front_particles(x: torch.Tensor, spacing: float, q: float = 0.995) -> float:
    """The q-quantile of the particles' x, plus half a particle spacing (a particle stands for its share)."""
    return float(torch.quantile(x[:, 0].double(), q)) + 0.5 * spacing


def nearest_face_p2g(grid, x: torch.Tensor, v: torch.Tensor, stencils=None):
    """PhiFlow's transfer as a hypothesis for ``--nearest-scatter``: each face the mean velocity of the
    particles nearest to it (``sim.transfer.p2g``'s signature and outputs; no stencils)."""
    us, ws = [], []
    for a in range(grid.dim):
        shape = grid.face_shape(a)
        idx = torch.round(x / grid.dx - torch.tensor(face_offset(grid.dim, a), dtype=x.dtype)).long()
        idx = torch.minimum(idx.clamp_min(0), torch.tensor(shape) - 1)
        flat = idx[:, 0]
        for d in range(1, grid.dim):
            flat = flat * shape[d] + idx[:, d]
        n = math.prod(shape)
        num = torch.zeros(n, dtype=x.dtype).index_add_(0, flat, v[:, a])
        den = torch.zeros(n, dtype=x.dtype).index_add_(0, flat, torch.ones_like(v[:, a]))
        us.append(torch.where(den > 0, num / den.clamp_min(1e-12), torch.zeros_like(num)).view(shape))
        ws.append(den.view(shape))
    return us, ws


def run(cells: int, t_max: float = 3.4, samples: int = 35, **params) -> dict:
    """Simulate and return T, Z (level set), Z (particles) and timings."""
    a = 0.25
    scene = dam_scene(cells, a, **params)
    model = scene.model()
    s = seed_particles(scene)
    tscale = math.sqrt(2 * G / a)
    Ts = np.linspace(0, t_max, samples + 1)
    out = {"T": [], "Z_levelset": [], "Z_particles": []}
    t0 = time.perf_counter()
    steps = 0
    for T in Ts:
        if T > 0:
            s, infos = advance_to(s, model, float(T) / tscale)
            steps += len(infos)
        out["T"].append(float(T))
        out["Z_levelset"].append(front_levelset(model.grid, s.x) / a)
        out["Z_particles"].append(front_particles(s.x, scene.dx / 2) / a)
    out["seconds"] = time.perf_counter() - t0
    out["steps"] = steps
    out["particles"] = int(s.x.shape[0])
    out["grid"] = list(scene.shape)
    return out


def errors(T, Z, ref_T=TABLE2_T, ref_Z=TABLE2_Z) -> dict:
    """Relative front error at the reference times inside the simulated range: mean |·|, signed mean, max |·|."""
    T, Z = np.asarray(T), np.asarray(Z)
    rt, rz = np.asarray(ref_T), np.asarray(ref_Z)
    keep = rt <= T[-1] + 1e-9
    rel = np.interp(rt[keep], T, Z) / rz[keep] - 1
    return {"mean_abs": float(np.abs(rel).mean()), "mean": float(rel.mean()), "max_abs": float(np.abs(rel).max()),
            "per_point": [round(float(r), 4) for r in rel]}


def delayed_errors(T, Z, delay: float = 0.25, ref_T=TABLE2_T, ref_Z=TABLE2_Z) -> dict:
    """:func:`errors` with the simulated clock delayed by ``delay`` (in T): Z_sim(T_ref − delay) vs Z_ref.

    Not part of the validation's main figure. Third-party code (the ENTROPY project's liquid validation,
    ``CLOCK_DELAY = 0.25``) states that Table 2's clock is a normalisation rather than the moment of release
    and that solvers releasing the column at once reach z/a = 1.44 about 0.25 earlier (citing Landet et al.
    2018: 0.21–0.27); we could not check that against the paper, so it is reported, never tested alone.
    """
    T, Z = np.asarray(T), np.asarray(Z)
    rt, rz = np.asarray(ref_T), np.asarray(ref_Z)
    keep = (rt - delay >= 0) & (rt - delay <= T[-1] + 1e-9)
    rel = np.interp(rt[keep] - delay, T, Z) / rz[keep] - 1
    return {"delay": delay, "mean_abs": float(np.abs(rel).mean()), "mean": float(rel.mean()),
            "max_abs": float(np.abs(rel).max())}


def run_phiflow(cells: int, t_max: float = 3.4, samples: int = 35, cfl: float = 1.0) -> dict:
    """PhiFlow's own FLIP recipe (bench/phiflow_baseline.py) on the same column, fronts measured by the same rules.

    The sub-step follows our CFL rule (``cfl`` cells per sub-step at the fastest particle plus sqrt(g·dx)).
    Needs ``pip install .[bench]``.
    """
    import warnings

    from phi.field._point_cloud import distribute_points
    from phi.torch import TORCH
    from phi.torch.flow import Box, CenteredGrid, StaggeredGrid, advect, extrapolation, field, fluid, resample, vec
    from phi.torch.flow import math as pmath

    from phiflow_baseline import _int32_index_overflow_fix
    from sim.grid import Grid

    a = 0.25
    scene = dam_scene(cells, a)
    dx = scene.dx
    res = dict(x=scene.shape[0], y=scene.shape[1])
    bounds = Box(x=scene.size[0], y=scene.size[1])
    walls = extrapolation.ZERO
    grid = Grid(scene.shape, dx)

    def step(particles, dt):
        grid_v = prev = field.finite_fill(resample(particles, StaggeredGrid(0, walls, bounds, **res), scatter=True,
                                                   outside_handling="clamp"))
        occupied = resample(field.mask(particles), CenteredGrid(0, grid_v.extrapolation.spatial_gradient(),
                                                                grid_v.bounds, grid_v.resolution),
                            scatter=True, outside_handling="clamp")
        grid_v, _ = fluid.make_incompressible(grid_v + vec(x=0.0, y=-G) * dt, (), active=occupied)
        particles += resample(grid_v - prev, to=particles)
        particles = advect.points(particles, grid_v, dt, advect.finite_rk4)
        return fluid.boundary_push(particles, [~bounds], separation=0.5 * dx)

    out = {"T": [], "Z_levelset": [], "Z_particles": []}
    t0 = time.perf_counter()
    steps = 0
    with warnings.catch_warnings(), _int32_index_overflow_fix():
        warnings.simplefilter("ignore")
        pmath.use(TORCH)
        pmath.seed(0)
        particles = distribute_points(Box(x=(0, a), y=(0, 2 * a)), points_per_cell=4, bounds=bounds, **res) * (0.0, 0.0)
        tscale = math.sqrt(2 * G / a)
        t = 0.0
        for T in np.linspace(0, t_max, samples + 1):
            t_end = float(T) / tscale
            while t < t_end - 1e-9 * max(t_end, 1e-9):
                vmax = float(np.abs(particles.values.numpy("points,vector")).max())
                dt = cfl * dx / (vmax + math.sqrt(G * dx))
                dt = (t_end - t) / math.ceil((t_end - t) / dt)
                particles = step(particles, dt)
                t += dt
                steps += 1
            x = torch.tensor(particles.geometry.center.numpy("points,vector"), dtype=torch.float32)
            out["T"].append(float(T))
            out["Z_levelset"].append(front_levelset(grid, x) / a)
            out["Z_particles"].append(front_particles(x, dx / 2) / a)
    out.update(seconds=time.perf_counter() - t0, steps=steps, particles=int(x.shape[0]), grid=list(scene.shape))
    return out


def _parse_sets(items):
    names = {f.name for f in fields(Params)}
    out = {}
    for it in items or ():
        k, v = it.split("=", 1)
        if k not in names:
            raise SystemExit(f"--set: unknown Params field {k!r}")
        out[k] = v.lower() == "true" if v.lower() in ("true", "false") else (int(v) if v.isdigit() else float(v))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", type=int, nargs="+", default=[32])
    ap.add_argument("--t-max", type=float, default=3.4)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--set", action="append", help="Params field=value")
    ap.add_argument("--phiflow", action="store_true", help="also run PhiFlow's FLIP recipe (pip install .[bench])")
    ap.add_argument("--phiflow-cfl", type=float, default=1.0, help="PhiFlow's sub-step in cells (ours: --set cfl=...)")
    ap.add_argument("--nearest-scatter", action="store_true",
                    help="ours with PhiFlow's nearest-face transfer to the grid (a hypothesis)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    if args.phiflow_cfl <= 0:
        ap.error("--phiflow-cfl: must be > 0")
    torch.set_num_threads(args.threads)
    if args.nearest_scatter:
        import sim.flip
        sim.flip.p2g = nearest_face_p2g
    params = _parse_sets(args.set)
    result = {"reference": "Martin & Moyce 1952, Table 2 (n^2 = 2, a = 2.25 in)", "fig3_vs_table2_max_dZ": cross_check(),
              "params": params, "phiflow_cfl": args.phiflow_cfl, "nearest_scatter": args.nearest_scatter,
              "runs": {}}
    jobs = [("ours", c) for c in args.cells] + ([("phiflow", c) for c in args.cells] if args.phiflow else [])
    for who, c in jobs:
        r = run(c, args.t_max, **params) if who == "ours" else run_phiflow(c, args.t_max, args.phiflow_cfl)
        for rule in ("particles", "levelset"):
            r[f"error_{rule}"] = errors(r["T"], r[f"Z_{rule}"])
            r[f"error_{rule}_fig3"] = errors(r["T"], r[f"Z_{rule}"], FIG3_T, FIG3_Z)
            r[f"error_{rule}_delayed"] = delayed_errors(r["T"], r[f"Z_{rule}"])
        result["runs"][f"{who}_{c}"] = r
        print(f"{who:7s} {c:3d} cells {r['grid']} {r['particles']} particles {r['steps']} steps {r['seconds']:.1f} s")
        for rule in ("particles", "levelset"):
            e, f, d = r[f"error_{rule}"], r[f"error_{rule}_fig3"], r[f"error_{rule}_delayed"]
            print(f"   front by {rule:9s}: vs Table 2 mean|e| {100 * e['mean_abs']:5.2f} % (signed "
                  f"{100 * e['mean']:+.2f} %, max {100 * e['max_abs']:.2f} %); vs Fig. 3 {100 * f['mean_abs']:.2f} %;"
                  f" Table 2 with a 0.25 clock delay {100 * d['mean_abs']:.2f} % (signed {100 * d['mean']:+.2f} %)")
            print(f"      per point: {e['per_point']}")
    if args.out:
        from sim.sequence import atomic_write_json
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        atomic_write_json(Path(args.out), result)
    return result


if __name__ == "__main__":
    main()
