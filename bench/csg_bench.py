"""Solid CSG benchmark: the compiled CSG program (sim/native.cpp's ``csg``) against the eager torch trees,
timed in the same run.

``Solids.sdf`` (obstacles and walls) of each built-in scene with solids, at uniform random points of its
domain, in three sizes:

- ``jet``: 9 × 400 points in float64, the size of one ramp-jet query of an edit's Jacobian (the solve
  asks thousands of these, where each eager op's fixed cost is the time);
- ``design``: 25,000 points in float64;
- ``particles``: 300,000 points in float32, about the candidates of a push-out at the paper's grids.

Each case: the median of ``--repeat`` timings of each path, their ratio, and the largest difference of
the two (rounding). Writes bench/results/csg.json. Usage: python bench/csg_bench.py [--repeat 7]
[--threads 2]
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sim import native  # noqa: E402
from sim.scene import load_scene  # noqa: E402
from sim.sequence import atomic_write_json  # noqa: E402

SCENES = ("washer", "lighthouse", "waterfall", "spirits")
CASES = {"jet": (9 * 400, torch.float64), "design": (25_000, torch.float64), "particles": (300_000, torch.float32)}


def timed(f, repeat: int) -> float:
    f()
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        f()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default="bench/results/csg.json")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    if native.module() is None:
        print("csg_bench: no compiled kernels on this machine", file=sys.stderr)
        return 1
    torch.manual_seed(0)
    rows = []
    for name in SCENES:
        scene = load_scene(name)
        solids = scene.solid_geometry()
        if not solids.shapes:
            continue
        for case, (n, dtype) in CASES.items():
            x = torch.rand(n, scene.dim, dtype=dtype) * torch.tensor(scene.grid.size, dtype=dtype)
            with native.disabled():
                eager_s = timed(lambda: solids.sdf(x), args.repeat)
                want = solids.sdf(x)
            compiled_s = timed(lambda: solids.sdf(x), args.repeat)
            row = {"scene": name, "case": case, "points": n, "dtype": str(dtype).removeprefix("torch."),
                   "eager_ms": eager_s * 1e3, "compiled_ms": compiled_s * 1e3, "speedup": eager_s / compiled_s,
                   "max_difference_m": float((solids.sdf(x) - want).abs().max())}
            rows.append(row)
            print(f"{name:10s} {case:9s} {n:>7d} {row['dtype']:7s} eager {row['eager_ms']:8.3f} ms  "
                  f"compiled {row['compiled_ms']:8.3f} ms  {row['speedup']:5.1f}x  "
                  f"(differ by at most {row['max_difference_m']:.2g} m)", flush=True)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out, {"threads": args.threads, "repeat": args.repeat, "rows": rows})
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
