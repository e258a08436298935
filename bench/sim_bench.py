"""Simulator benchmark: seconds per FLIP step on the dam break, against baselines timed in the same run.

Cases: 2D 128×64 (4 particles/cell), 3D 64×32×32 and 128×64×64 (8/cell).
Each of our steps uses the fixed dt = 1/120 s that the PhiFlow baseline takes.
Our step runs three ways, interleaved: the default (the compiled CPU kernels of
sim/native.py, the volume correction of sim/density.py on), without the volume
correction (``with/without`` is the ratio of their medians) and on the eager
torch path (``eager/compiled``: what the compiled kernels buy, same run).
Baselines, timed here and now (the machines are shared and noisy, so only
ratios are reported as results):

- PhiFlow's own FLIP recipe, torch backend (``pip install .[bench]``);
  skipped with a note if phiflow is missing;
- the transfer floor (:func:`transfer_floor`): on the particles of the
  benchmarked step, the 2^d multilinear weights on each face lattice, a
  scatter of the d velocity components and a gather of them back, the least
  any FLIP step on these particles must do; ``step/floor`` is ours over it
  (vectorised eager torch: the compiled transfers beat it, so the same work
  is also timed on the compiled kernels, ``step/c.floor``);
- the older, looser one: one ``index_add_`` of N values into a grid of the
  same size (not the same work: one component, one weight per particle).

Memory (issue 12, target 4), on ``--memory-case`` (3D 128×64×64 by default):
the peak RSS of ``liquidctl simulate`` in a fresh process
(:func:`simulate_peak_rss`) and what one step allocates, attributed to the
sim/ function and op, in particle-sized tensors of N×d float32
(:func:`step_allocations`; CPU allocations only).

Writes ``bench/results/sim.json`` and prints a table.
Usage: python bench/sim_bench.py [--steps N] [--cases 2d128,3d64,3d128] [--no-phiflow]
       [--memory-case 3d128|none] [--rss-frames 3] [--profile-steps 2]
"""
from __future__ import annotations

import argparse
import contextlib
import itertools
import json
import math
import re
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sim import native  # noqa: E402
from sim.sequence import atomic_write_json  # noqa: E402
from sim.flip import step  # noqa: E402
from sim.grid import Grid  # noqa: E402
from sim.scene import load_scene, seed_particles  # noqa: E402
from sim.transfer import face_offset  # noqa: E402

DT = 1.0 / 120.0
CASES = {"2d128": ("dam2d", 128), "3d64": ("dam3d", 64), "3d128": ("dam3d", 128)}


def time_ours(name: str, res: int, steps: int, device: str):
    """Our step three ways, interleaved step by step: the default (compiled CPU kernels, volume correction),
    without the volume correction, and on the eager torch path (sim/native.py switched off).

    All three start from the same seeded particles; alternating them makes the shared machine's load
    fall on all alike, so ``with/without`` is the correction's cost and ``eager/compiled`` what the
    compiled kernels buy. Returns the timings and the default run's last state.
    """
    scene = load_scene(name).with_resolution(res)
    models = {k: scene.model(device) for k in ("on", "off", "eager")}
    models["off"].params = replace(models["off"].params, volume_correction=False)
    modes = {"on": contextlib.nullcontext, "off": contextlib.nullcontext, "eager": native.disabled}
    states = {k: seed_particles(scene, device) for k in models}
    for k in models:
        with modes[k]():
            states[k], _ = step(states[k], models[k], DT)        # warm-up (allocator, first-call costs)
    rows = {k: [] for k in models}
    for _ in range(steps):
        for k in models:
            with modes[k]():
                t0 = time.perf_counter()
                states[k], info = step(states[k], models[k], DT)
                rows[k].append((time.perf_counter() - t0, info))
    on = rows["on"]
    med, med_off, med_eager = (statistics.median(r[0] for r in rows[k]) for k in ("on", "off", "eager"))
    return {"seconds_per_step": med,
            "transfer_s": statistics.median(r[1].transfer_s for r in on),
            "pressure_s": statistics.median(r[1].pressure_s for r in on),
            "advect_s": statistics.median(r[1].advect_s for r in on),
            "volume_s": statistics.median(r[1].volume_s for r in on),
            "pressure_iterations": [r[1].projection.iterations for r in on],
            "volume_iterations": [r[1].volume_iterations for r in on],
            "seconds_per_step_uncorrected": med_off,
            "correction_cost_ratio": med / med_off,
            "compiled_kernels": native.module() is not None,
            "seconds_per_step_eager": med_eager,
            "eager_over_compiled": med_eager / med,
            "particles": int(states["on"].x.shape[0]), "cells": list(scene.shape), "dx": scene.dx}, states["on"]


def time_scatter_floor(n_particles: int, shape, repeats: int = 5) -> float:
    """One index_add_ of n values into a grid of ``shape`` cells (random cells, sorted as P2G sees them)."""
    cells = 1
    for s in shape:
        cells *= s
    idx = torch.randint(0, cells, (n_particles,)).sort().values
    val = torch.rand(n_particles)
    out = torch.zeros(cells)
    times = []
    for _ in range(repeats):
        out.zero_()
        t0 = time.perf_counter()
        out.index_add_(0, idx, val)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _sync(device) -> None:
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize(device)


def floor_stencil(x: torch.Tensor, dx: float, shape, axis: int):
    """Multilinear weights of particles x (N, d) m on the face lattice of ``axis`` (``shape`` + 1 along it).

    Returns ``idx`` (2^d, N) int32 flat sample indices, ``w`` (2^d, N) weights (sum 1 per particle) and the
    lattice's sample count: the same samples and weights as sim/transfer.py's ``stencil`` on that lattice,
    computed directly (one flat base index per particle plus a constant offset per corner).
    """
    d = x.shape[1]
    dev = x.device
    fshape = list(shape)
    fshape[axis] += 1
    off = torch.full((d,), 0.5, dtype=x.dtype, device=dev)
    off[axis] = 0.0
    q = x / dx - off                                                            # (N, d), in samples
    base = torch.minimum(torch.floor(q).clamp_min(0), torch.tensor(fshape, dtype=x.dtype, device=dev) - 2)
    f = (q - base).clamp(0.0, 1.0)
    strides = [math.prod(fshape[b + 1:]) for b in range(d)]
    st = torch.tensor(strides, dtype=torch.int32, device=dev)
    corners = torch.tensor(list(itertools.product((0, 1), repeat=d)), device=dev)      # (2^d, d), last axis fastest
    idx = (base.int() * st).sum(1, dtype=torch.int32)[None] + (corners.int() * st).sum(1, dtype=torch.int32)[:, None]
    fb = torch.stack([1 - f.T, f.T])                                            # (2, d, N): weight of bit 0 / 1
    w = fb[corners[:, 0], 0]
    for b in range(1, d):                                                       # w_k = Π_b fb[bit_kb, b]
        w = w * fb[corners[:, b], b]
    return idx, w, math.prod(fshape)


def floor_scatter(st, v: torch.Tensor) -> list[torch.Tensor]:
    """P2G-like: for each axis a, Σ_p w_pk·v_pa into its face lattice with one ``index_add_``: flat (samples,) grids."""
    out = []
    for a, (idx, w, n) in enumerate(st):
        g = torch.zeros(n, dtype=v.dtype, device=v.device)
        g.index_add_(0, idx.reshape(-1), (w * v[:, a]).reshape(-1))
        out.append(g)
    return out


def floor_gather(st, grids: list[torch.Tensor]) -> torch.Tensor:
    """G2P-like: Σ_k w_pk·u_a[i_pk] at every particle for each axis: (N, d)."""
    return torch.stack([(g[idx] * w).sum(0) for g, (idx, w, _) in zip(grids, st)], dim=1)


def transfer_floor(x: torch.Tensor, v: torch.Tensor, dx: float, shape, repeats: int = 5) -> dict:
    """Seconds of the memory floor of our transfers on particles x (N, d) m, v (N, d) m/s, cells ``shape`` of dx m.

    The floor: compute the 2^d multilinear weights of every particle on each of the d face lattices
    (:func:`floor_stencil`), scatter the d velocity components with them (:func:`floor_scatter`) and
    gather the d components back (:func:`floor_gather`). Every FLIP step on these particles does at least
    this (ours also splats weight sums and a level set, gathers three channels and the midpoint rule's
    second sample), so step / floor counts how many such floors a step costs.

    Each part is best of ``repeats`` (the machine is shared: the best is the least disturbed run).
    Returns ``floor_s`` (best total), ``weights_s``, ``scatter_s``, ``gather_s``.
    """
    dev = x.device
    best = dict.fromkeys(("floor_s", "weights_s", "scatter_s", "gather_s"), math.inf)
    for _ in range(repeats):
        _sync(dev)
        t0 = time.perf_counter()
        st = [floor_stencil(x, dx, shape, a) for a in range(x.shape[1])]
        _sync(dev)
        t1 = time.perf_counter()
        grids = floor_scatter(st, v)
        _sync(dev)
        t2 = time.perf_counter()
        floor_gather(st, grids)
        _sync(dev)
        t3 = time.perf_counter()
        for k, s in (("floor_s", t3 - t0), ("weights_s", t1 - t0), ("scatter_s", t2 - t1), ("gather_s", t3 - t2)):
            best[k] = min(best[k], s)
    return best


def compiled_transfer_floor(x: torch.Tensor, v: torch.Tensor, dx: float, shape, repeats: int = 5) -> float | None:
    """Seconds of the same floor on the compiled kernels (sim/native.py), best of ``repeats``: each velocity
    component splatted onto its face lattice with its weight sums, then the d components gathered back. The
    compiled transfers beat the eager floor above, so this is the floor they are measured against.
    None where the kernels are not built (or x is not a CPU tensor)."""
    if not native.usable(x, v):
        return None
    grid = Grid(tuple(shape), dx)
    faces = [grid.face_shape(a) for a in range(grid.dim)]
    offsets = [face_offset(grid.dim, a) for a in range(grid.dim)]
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        grids = [native.splat(x, v[:, a:a + 1], dx, offsets[a], faces[a])[:1] for a in range(grid.dim)]
        native.sample_faces(grids, x, dx, offsets)
        best = min(best, time.perf_counter() - t0)
    return best


# The child of simulate_peak_rss: runs `liquidctl simulate` in a fresh interpreter, so nothing else this
# benchmark did (other cases, PhiFlow) is in its peak. Its peaks come from /proc/self/status's VmHWM, the
# high-water mark of this process's own address space: ru_maxrss (self or RUSAGE_CHILDREN, via wait4 too)
# carries over the forked parent's peak across exec on Linux, so a child of a 1 GiB benchmark reads 1 GiB.
_RSS_CHILD = r"""
import json, resource, sys, tempfile
sys.path.insert(0, sys.argv[1])
def peak_kib():
    try:
        with open("/proc/self/status") as f:
            return next(int(l.split()[1]) for l in f if l.startswith("VmHWM:"))
    except OSError:                                   # not Linux: ru_maxrss is this process's own there
        r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        return r // 1024 if sys.platform == "darwin" else r
import torch
from liquidctl.cli import main
from liquidctl.simulate import simulate
from sim.scene import load_scene
from sim.sequence import Sequence
name, res, frames, device, mode = sys.argv[3], sys.argv[4], sys.argv[5], sys.argv[6], sys.argv[7]
scene = load_scene(name, int(res), int(frames))
imports_kib = peak_kib()
if mode == "seed":                                    # the seeding alone (simulate seeds twice: count, start)
    from sim.scene import seed_particles
    n, stats = int(seed_particles(scene, device).x.shape[0]), [{"substeps": 0}]
else:
    with tempfile.TemporaryDirectory() as d:
        main(["simulate", name, "--out", d + "/seq", "--resolution", res, "--frames", frames, "--device", device])
        stats = Sequence.open(d + "/seq").manifest["stats"]
    n = stats[-1]["particles"]
json.dump({"imports_kib": imports_kib, "peak_kib": peak_kib(), "substeps": sum(s["substeps"] for s in stats),
           "particles": n, "cells": list(scene.shape)}, open(sys.argv[2], "w"))
"""


def _child_peak(name: str, res: int, frames: int, device: str, mode: str) -> dict:
    root = Path(__file__).resolve().parents[1]
    with tempfile.TemporaryDirectory() as d:
        report = Path(d) / "rss.json"
        proc = subprocess.run([sys.executable, "-c", _RSS_CHILD, str(root), str(report), name, str(res),
                               str(frames), device, mode], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        if proc.returncode != 0 or not report.exists():
            raise RuntimeError(f"simulate child failed ({proc.returncode}): {proc.stderr.decode()[-2000:]}")
        return json.loads(report.read_text())


def simulate_peak_rss(name: str, res: int, frames: int, device: str = "cpu") -> dict:
    """Peak resident memory of ``liquidctl simulate NAME --resolution RES --frames FRAMES`` in a fresh process.

    Returns bytes: ``peak_rss_bytes`` (the whole run), ``imports_rss_bytes`` (the interpreter with torch
    and the package imported, before simulating), ``seed_rss_bytes`` (the peak of another fresh process
    that only imports and seeds the scene's particles: where it is close to the run's, seeding, not the
    steps, sets the peak) and the run's peak above its imports in particle-sized tensors (N×d float32),
    with the run's particles, cells and sub-steps.
    """
    child = _child_peak(name, res, frames, device, "simulate")
    seed = _child_peak(name, res, frames, device, "seed")
    peak, base = child["peak_kib"] * 1024, child["imports_kib"] * 1024
    ptensor = child["particles"] * len(child["cells"]) * 4
    return {"peak_rss_bytes": peak, "imports_rss_bytes": base, "seed_rss_bytes": seed["peak_kib"] * 1024,
            "frames": frames, "substeps": child["substeps"], "particles": child["particles"],
            "cells": child["cells"], "particle_tensor_bytes": ptensor,
            "above_imports_particle_tensors": (peak - base) / ptensor,
            "seed_above_imports_particle_tensors": (seed["peak_kib"] - seed["imports_kib"]) * 1024 / ptensor}


_SITE = re.compile(r"((?:sim|liquidctl)/\w+\.py)\(\d+\): (\w+)")


def step_allocations(name: str, res: int, steps: int = 2, device: str = "cpu", top: int = 12) -> dict:
    """What one FLIP step allocates, from torch.profiler's memory events, on scene NAME at resolution RES.

    After one warm-up step, ``steps`` steps run under the profiler (profile_memory, with_stack). Every
    allocation is attributed to the sim/ or liquidctl/ function it happens in and the outermost aten op
    that function called. Sizes are also given in particle-sized tensors (N×d float32 bytes).
    Returns, per step: ``peak_live_bytes`` (the most bytes the step holds at once beyond what was live
    when it began; ``peak_at``: the function and op of the allocation that reached it), ``allocated_bytes`` and ``allocations`` (the profiler sees no free of a block allocated
    before it started, so the first step's live peak is an upper bound; the later ones are exact); and ``sites``: per (function, op), the
    largest single allocation, the count and the bytes per step, largest first (``top`` of them).
    """
    from torch.profiler import ProfilerActivity, profile, record_function

    scene = load_scene(name).with_resolution(res)
    model = scene.model(device)
    state = seed_particles(scene, device)
    state, _ = step(state, model, DT)                       # warm-up: first-call costs stay out
    n = int(state.x.shape[0])
    with profile(activities=[ProfilerActivity.CPU], profile_memory=True, with_stack=True) as prof:
        for k in range(steps):
            with record_function(f"bench_step_{k}"):
                state, _ = step(state, model, DT)
    ptensor = n * scene.dim * 4
    mem, spans = [], []
    for e in prof.profiler.kineto_results.events():
        try:
            nm = e.name()
        except UnicodeDecodeError:          # a few Python-tracer names are not UTF-8; none is ours
            continue
        if nm == "[memory]":
            mem.append((e.start_ns(), e.nbytes(), e.start_thread_id()))
        else:
            spans.append((e.start_ns(), -e.end_ns(), nm, e.start_thread_id()))
    mem.sort()
    spans.sort()
    windows = sorted((s, -ne) for s, ne, nm, _ in spans if nm.startswith("bench_step_"))
    # attribute each allocation: sweep the (nested) spans in start order, one open-span stack per thread
    sites: dict[tuple[str, str], dict] = {}
    stacks: dict[int, list] = {}
    where: list[str | None] = []          # per memory event: its function and op (None for a free)
    j = 0
    for t, nbytes, tid in mem:
        while j < len(spans) and spans[j][0] <= t:
            s, ne, nm, th = spans[j]
            st = stacks.setdefault(th, [])
            while st and st[-1][0] < s:
                st.pop()
            st.append((-ne, nm))
            j += 1
        if nbytes <= 0:
            where.append(None)
            continue
        st = stacks.setdefault(tid, [])
        while st and st[-1][0] < t:
            st.pop()
        site, op = "(outside sim/)", "-"
        for i in range(len(st) - 1, -1, -1):
            m = _SITE.search(st[i][1])
            if m:
                site = f"{m.group(1)}:{m.group(2)}"
                op = next((nm for _, nm in st[i + 1:] if nm.startswith("aten::")), "-")
                break
        where.append(f"{site} {op}")
        r = sites.setdefault((site, op), {"site": site, "op": op, "largest_bytes": 0, "count": 0, "bytes": 0})
        r["largest_bytes"] = max(r["largest_bytes"], nbytes)
        r["count"] += 1
        r["bytes"] += nbytes
    per_step = []
    for s, e in windows:
        live = peak = alloc = count = 0
        at = None
        for (t, nbytes, _), w in zip(mem, where):
            if s <= t <= e:
                live += nbytes
                if live > peak:
                    peak, at = live, w
                if nbytes > 0:
                    alloc += nbytes
                    count += 1
        per_step.append({"peak_live_bytes": peak, "peak_live_particle_tensors": peak / ptensor, "peak_at": at,
                         "allocated_bytes": alloc, "allocated_particle_tensors": alloc / ptensor,
                         "allocations": count})
    rows = sorted(sites.values(), key=lambda r: -r["largest_bytes"])[:top]
    for r in rows:
        r["largest_particle_tensors"] = r["largest_bytes"] / ptensor
        r["count"] /= steps
        r["bytes"] /= steps
        r["particle_tensors_per_step"] = r["bytes"] / ptensor
    return {"particles": n, "cells": list(scene.shape), "steps": steps, "particle_tensor_bytes": ptensor,
            "per_step": per_step, "sites": rows}


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--cases", default="2d128,3d64,3d128")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--no-phiflow", action="store_true")
    ap.add_argument("--memory-case", default="3d128",
                    help="case whose `simulate` peak RSS and per-step allocations are measured ('none': skip)")
    ap.add_argument("--rss-frames", type=int, default=3, help="frames of the peak-RSS `simulate` run")
    ap.add_argument("--profile-steps", type=int, default=2, help="steps under the memory profiler")
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "sim.json"))
    args = ap.parse_args(argv)
    phiflow = None
    if not args.no_phiflow:
        import phiflow_baseline
        phiflow = phiflow_baseline if phiflow_baseline.available() else None
        if phiflow is None:
            print("note: phiflow not installed (pip install -e '.[bench]'); PhiFlow column skipped")
    results = {"torch": torch.__version__, "threads": torch.get_num_threads(), "device": args.device,
               "dt": DT, "cases": {}}
    for key in args.cases.split(","):
        name, res = CASES[key]
        ours, last = time_ours(name, res, args.steps, args.device)
        floor = time_scatter_floor(ours["particles"], ours["cells"])
        tfloor = transfer_floor(last.x, last.v, ours["dx"], ours["cells"])
        tfloor["compiled_floor_s"] = compiled_transfer_floor(last.x, last.v, ours["dx"], ours["cells"])
        row = {"ours": ours, "scatter_floor_s": floor, "ours_over_floor": ours["seconds_per_step"] / floor,
               "transfer_floor": tfloor, "ours_over_transfer_floor": ours["seconds_per_step"] / tfloor["floor_s"],
               "transfer_over_transfer_floor": ours["transfer_s"] / tfloor["floor_s"]}
        if tfloor["compiled_floor_s"]:
            row["ours_over_compiled_floor"] = ours["seconds_per_step"] / tfloor["compiled_floor_s"]
            row["transfer_over_compiled_floor"] = ours["transfer_s"] / tfloor["compiled_floor_s"]
        if phiflow is not None:
            dim = 2 if key.startswith("2d") else 3
            pf = phiflow.time_phiflow_flip(dim, res, steps=2 if res >= 128 and dim == 3 else args.steps)
            row["phiflow"] = pf
            row["speedup_vs_phiflow"] = pf["seconds_per_step"] / ours["seconds_per_step"]
        results["cases"][key] = row
        print(f"{key}: done", flush=True)
    if args.memory_case != "none":
        name, res = CASES[args.memory_case]
        results["memory"] = {"case": args.memory_case,
                             "simulate": simulate_peak_rss(name, res, args.rss_frames, args.device),
                             "step": step_allocations(name, res, args.profile_steps, args.device)}
        print("memory: done", flush=True)
    hdr = f"{'case':7s} {'cells':>12s} {'particles':>9s} {'s/step':>7s} {'transfer':>8s} {'pressure':>8s} " \
          f"{'volume':>7s} {'advect':>7s} {'CG it':>6s} {'vol it':>6s} {'w/o corr':>8s} {'with/without':>12s} " \
          f"{'eager s/step':>12s} {'eager/compiled':>14s} " \
          f"{'PhiFlow s/step':>14s} {'speed-up':>8s} {'× scatter floor':>15s} {'floor ms':>8s} {'step/floor':>10s} " \
          f"{'transfer/floor':>14s} {'compiled floor ms':>17s} {'step/c.floor':>12s} {'transfer/c.floor':>16s}"
    print(hdr)
    for key, row in results["cases"].items():
        o = row["ours"]
        pf = row.get("phiflow", {}).get("seconds_per_step")
        pf_s = f"{pf:.3f}" if pf else "-"
        sp_s = f"{row['speedup_vs_phiflow']:.1f}x" if pf else "-"
        print(f"{key:7s} {'x'.join(map(str, o['cells'])):>12s} {o['particles']:9d} {o['seconds_per_step']:7.3f} "
              f"{o['transfer_s']:8.3f} {o['pressure_s']:8.3f} {o['volume_s']:7.3f} {o['advect_s']:7.3f} "
              f"{statistics.median(o['pressure_iterations']):6.0f} {statistics.median(o['volume_iterations']):6.0f} "
              f"{o['seconds_per_step_uncorrected']:8.3f} {o['correction_cost_ratio']:11.2f}x "
              f"{o['seconds_per_step_eager']:12.3f} {o['eager_over_compiled']:13.2f}x "
              f"{pf_s:>14s} {sp_s:>8s} "
              f"{row['ours_over_floor']:14.0f}x {1e3 * row['transfer_floor']['floor_s']:8.1f} "
              f"{row['ours_over_transfer_floor']:9.1f}x {row['transfer_over_transfer_floor']:13.1f}x "
              + (f"{1e3 * row['transfer_floor']['compiled_floor_s']:17.1f} {row['ours_over_compiled_floor']:11.1f}x "
                 f"{row['transfer_over_compiled_floor']:15.1f}x" if "ours_over_compiled_floor" in row else
                 f"{'-':>17s} {'-':>12s} {'-':>16s}"))
    if "memory" in results:
        print_memory(results["memory"])
    atomic_write_json(Path(args.out), results)
    print(f"wrote {args.out}")


def print_memory(mem: dict) -> None:
    """The memory section of the results, in MiB and particle-sized tensors (N×d float32)."""
    sim, st = mem["simulate"], mem["step"]
    mib = 2 ** 20
    print(f"memory ({mem['case']}, {'x'.join(map(str, sim['cells']))}, {sim['particles']} particles; "
          f"particle tensor {sim['particle_tensor_bytes'] / mib:.1f} MiB):")
    print(f"  simulate, {sim['frames']} frames ({sim['substeps']} sub-steps): peak RSS "
          f"{sim['peak_rss_bytes'] / mib:.0f} MiB, after imports {sim['imports_rss_bytes'] / mib:.0f} MiB, "
          f"difference {sim['above_imports_particle_tensors']:.1f} particle tensors; a process that only seeds: "
          f"{sim['seed_rss_bytes'] / mib:.0f} MiB ({sim['seed_above_imports_particle_tensors']:.1f} above its imports)")
    for k, s in enumerate(st["per_step"]):
        print(f"  step {k}: peak live {s['peak_live_bytes'] / mib:.0f} MiB ({s['peak_live_particle_tensors']:.1f} "
              f"particle tensors, reached in {s['peak_at']}), allocated {s['allocated_particle_tensors']:.0f} particle tensors in "
              f"{s['allocations']} allocations")
    print(f"  {'largest allocations, per step':44s} {'op':24s} {'largest':>8s} {'count':>6s} {'total':>7s}  (particle tensors)")
    for r in st["sites"]:
        print(f"  {r['site']:44s} {r['op']:24s} {r['largest_particle_tensors']:8.2f} {r['count']:6.0f} "
              f"{r['particle_tensors_per_step']:7.1f}")


if __name__ == "__main__":
    main()
