"""Moving-solid pose benchmark: what posing a scene's solids costs each sub-step, against a baseline timed
in the same run.

A scene with a moving solid builds its model anew at every sub-step's pose (``sim.flip.Model.at``):
the solid cells, the closed faces and the prescribed normal velocity of each closed face. Timed:

- ``pose``: ``Model.at`` at a new time (median over ``--repeat`` poses);
- ``face_velocity``: its face velocities alone (the solids evaluated on the closed faces inside the
  domain);
- ``baseline``: the same face velocities with the solids evaluated on every face centre and then
  masked (what the model did before session 17), checked bit for bit against ``face_velocity``.

Writes bench/results/pose.json. Usage: python bench/pose_bench.py [--scene washer] [--resolution R]
[--repeat 3] [--threads 2]; no ``--resolution``: the scene's own (the paper's) grid.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sim.flip import inner_faces  # noqa: E402
from sim.scene import load_scene  # noqa: E402
from sim.sequence import atomic_write_json  # noqa: E402


def all_faces(model) -> list[torch.Tensor]:
    """The baseline: the solids' velocity at every face centre, kept on the closed faces inside the domain
    (no sources: the built-ins with moving solids have none)."""
    out = []
    for a in range(model.grid.dim):
        fc = model.grid.face_centers(a, model.device, model.dtype).reshape(-1, model.grid.dim)
        ua = model.solids.velocity(fc)[:, a].reshape(model.grid.face_shape(a))
        out.append(torch.where(inner_faces(model.closed_faces[a], a), ua, torch.zeros_like(ua)))
    return out


def _ms(f) -> tuple[float, object]:
    t0 = time.perf_counter()
    out = f()
    return (time.perf_counter() - t0) * 1e3, out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(prog="pose_bench.py", description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="washer")
    ap.add_argument("--resolution", type=int, default=None)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default="bench/results/pose.json")
    args = ap.parse_args(argv)
    if args.repeat < 1:
        ap.error("--repeat: at least 1")
    torch.set_num_threads(args.threads)
    scene = load_scene(args.scene, args.resolution)
    model = scene.model()
    if not model.solids.moving or model.sources:
        ap.error(f"--scene: {args.scene} has no moving solid, or has sources (the baseline covers neither)")
    times = {"pose": [], "face_velocity": [], "baseline": []}
    for i in range(args.repeat):
        t = 0.1 + 0.0137 * i                       # a new pose each time (Model.at keeps the last few)
        ms, posed = _ms(lambda: model.at(t))
        times["pose"].append(ms)
        ms, new = _ms(lambda: posed._face_velocity([]))
        times["face_velocity"].append(ms)
        ms, old = _ms(lambda: all_faces(posed))
        times["baseline"].append(ms)
        if not all(torch.equal(x, y) for x, y in zip(new, old)):
            raise SystemExit("face velocities differ from the baseline's")
    med = {k: statistics.median(v) for k, v in times.items()}
    result = {"scene": args.scene, "grid": list(scene.shape), "threads": args.threads, "repeat": args.repeat,
              "ms": times, "median_ms": med, "baseline_over_face_velocity": med["baseline"] / med["face_velocity"]}
    print(f"{args.scene} {'x'.join(map(str, scene.shape))}: pose {med['pose']:.0f} ms, of which face velocities "
          f"{med['face_velocity']:.0f} ms; on every face {med['baseline']:.0f} ms "
          f"({result['baseline_over_face_velocity']:.1f}x), bit for bit the same")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out, result)
    return result


if __name__ == "__main__":
    main()
