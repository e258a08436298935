"""Allocator benchmark: sub-steps of a scene's seeded liquid with glibc's malloc as it comes and with
:func:`sim.allocator.keep_freed_memory` (what the ``liquidctl`` command sets), timed in the same run.

Each mode runs in its own fresh process (malloc's settings are per process), the two alternating
``--rounds`` times. A process seeds the scene, takes one sub-step to warm up, then times ``--steps``
more (each ``sim.flip.step`` of the CFL step at the seeded state's speed) and reports the SHA-256 of
the last state's positions and velocities: the two modes must give the same bytes. Also reported: the
process's peak resident size (the price of keeping freed memory).

Writes bench/results/allocator.json. Usage: python bench/allocator_bench.py [--scene lighthouse]
[--resolution R] [--steps 3] [--rounds 2] [--threads 2]; no ``--resolution``: the scene's own (the
paper's) grid.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pose_bench import write_result  # noqa: E402
from sim.allocator import keep_freed_memory  # noqa: E402
from sim.errors import SceneError  # noqa: E402
from sim.flip import _speed, cfl_dt, step  # noqa: E402
from sim.scene import load_scene, seed_particles  # noqa: E402

MODES = ("system", "keep")


def child(scene_name: str, resolution: int | None, steps: int, threads: int, mode: str) -> dict:
    """One process's run (see the module docstring)."""
    kept = keep_freed_memory() if mode == "keep" else False
    torch.set_num_threads(threads)
    scene = load_scene(scene_name, resolution)
    model = scene.model()
    state = seed_particles(scene)
    dt = cfl_dt(model, _speed(model, state), 1 / scene.fps)
    state, _ = step(state, model, dt)
    ms = []
    for _ in range(steps):
        t = time.perf_counter()
        state, _ = step(state, model, dt)
        ms.append(1000 * (time.perf_counter() - t))
    digest = hashlib.sha256(state.x.numpy().tobytes() + state.v.numpy().tobytes()).hexdigest()
    return {"mode": mode, "set": kept, "ms": ms, "sha256": digest, "particles": int(state.x.shape[0]),
            "grid": list(scene.shape), "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(prog="allocator_bench.py", description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="lighthouse")
    ap.add_argument("--resolution", type=int, default=None)
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default="bench/results/allocator.json")
    ap.add_argument("--child", choices=MODES, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    for flag in ("steps", "rounds", "threads"):
        if getattr(args, flag) < 1:
            ap.error(f"--{flag}: at least 1")
    try:                                                # a bad scene or resolution: exit 2 here, not in a child
        load_scene(args.scene, args.resolution)
    except SceneError as e:
        ap.error(f"--scene/--resolution: {e}")
    if args.child:
        print(json.dumps(child(args.scene, args.resolution, args.steps, args.threads, args.child)))
        return {}
    runs = {m: [] for m in MODES}
    cmd = [sys.executable, __file__, "--scene", args.scene, "--steps", str(args.steps), "--threads", str(args.threads)]
    if args.resolution is not None:
        cmd += ["--resolution", str(args.resolution)]
    for _ in range(args.rounds):
        for m in MODES:
            out = subprocess.run(cmd + ["--child", m], capture_output=True, text=True, check=True).stdout
            runs[m].append(json.loads(out.strip().splitlines()[-1]))
    digests = {r["sha256"] for m in MODES for r in runs[m]}
    if len(digests) != 1:
        raise SystemExit("the two allocator settings gave different sub-steps")
    med = {m: statistics.median(t for r in runs[m] for t in r["ms"]) for m in MODES}
    rss = {m: max(r["peak_rss_mb"] for r in runs[m]) for m in MODES}
    first = runs["system"][0]
    result = {"scene": args.scene, "grid": first["grid"], "particles": first["particles"], "threads": args.threads,
              "steps": args.steps, "rounds": args.rounds, "set": all(r["set"] for r in runs["keep"]),
              "ms": {m: [r["ms"] for r in runs[m]] for m in MODES}, "median_ms": med, "peak_rss_mb": rss,
              "system_over_keep": med["system"] / med["keep"]}
    print(f"{args.scene} {'x'.join(map(str, first['grid']))}, {first['particles']} particles: a sub-step "
          f"{med['keep']:.0f} ms keeping freed memory, {med['system']:.0f} ms with malloc as it comes "
          f"({result['system_over_keep']:.2f}x), the same bytes; peak RSS {rss['keep']:.0f} / {rss['system']:.0f} MB")
    return write_result(args.out, result)


if __name__ == "__main__":
    main()
