"""Moving-solid pose benchmark: what posing a scene's solids costs each sub-step, against a baseline timed
in the same run.

A scene with a moving solid builds its model anew at every sub-step's pose (``sim.flip.Model.at``):
the solid cells, the closed faces and the prescribed normal velocity of each closed face. Timed:

- ``pose``: ``Model.at`` at a new time (median over ``--repeat`` poses);
- ``face_velocity``: its face velocities alone (the solids evaluated on the closed faces inside the
  domain);
- ``baseline``: the same face velocities with the solids evaluated on every face centre and then
  masked (what the model did before session 17), checked bit for bit against ``face_velocity``;
- ``push_out``: the push-out after advection (``Solids.push_out``) of the scene's seeded particles
  at the pose one sub-step (``SUBSTEP``) after their seeding, testing only the particles ``Model.near_solids`` keeps
  (``push_out_near``, with the time of that test) against testing every particle with the CSG
  (``push_out_all``, what the advection did before session 18), checked bit for bit;
- ``near_solids_gather`` (session 24): that test through the eager gather (``Grid.cell_of``'s flat
  indices, then an index), its baseline for ``near_solids``' compiled lookup (``Grid.cell_values``),
  checked bit for bit.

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

from sim import native  # noqa: E402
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


SUBSTEP = 1 / 300        # s: a paper-grid washer sub-step (CFL)


def push_out_particles(scene, posed) -> tuple[torch.Tensor, torch.Tensor, float]:
    """The scene's particles as seeded at time 0 (N, d) m (the solids at ``posed``, a sub-step later, hold a
    few of them, as after a sub-step's advection), zero velocities, and the fraction ``near_solids`` keeps."""
    from sim.scene import seed_particles

    x = seed_particles(scene).x
    return x, torch.zeros_like(x), float(posed.near_solids(x, posed.margin).float().mean())


def _ms(f) -> tuple[float, object]:
    t0 = time.perf_counter()
    out = f()
    return (time.perf_counter() - t0) * 1e3, out


def write_result(path: str, result: dict) -> dict:
    """The benchmark's JSON written atomically to ``path`` (its folder made), and returned."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out, result)
    return result


def scene_args(argv, prog: str, doc: str, scene: str, out: str):
    """The scene benchmarks' flags (--scene, --resolution, --repeat, --threads, --out), parsed and
    checked, torch's threads set: (argparse parser, args, the scene, its model)."""
    ap = argparse.ArgumentParser(prog=prog, description=doc.splitlines()[0])
    ap.add_argument("--scene", default=scene)
    ap.add_argument("--resolution", type=int, default=None)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default=out)
    args = ap.parse_args(argv)
    if args.repeat < 1:
        ap.error("--repeat: at least 1")
    torch.set_num_threads(args.threads)
    sc = load_scene(args.scene, args.resolution)
    return ap, args, sc, sc.model()


def main(argv=None) -> dict:
    ap, args, scene, model = scene_args(argv, "pose_bench.py", __doc__, "washer", "bench/results/pose.json")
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
    posed = model.at(SUBSTEP)
    x, v, candidates = push_out_particles(scene, posed)
    times.update(near_solids=[], near_solids_gather=[], push_out_near=[], push_out_all=[])
    for _ in range(args.repeat):
        ms, near = _ms(lambda: posed.near_solids(x, posed.margin))
        times["near_solids"].append(ms)
        with native.disabled():
            ms, gathered = _ms(lambda: posed.near_solids(x, posed.margin))
        times["near_solids_gather"].append(ms)
        if not torch.equal(near, gathered):
            raise SystemExit("the compiled cell lookup differs from the eager gather")
        ms, a = _ms(lambda: posed.solids.push_out(x, v, x, posed.margin, 0.5 * posed.grid.dx, candidates=near))
        times["push_out_near"].append(ms + times["near_solids"][-1])
        ms, b = _ms(lambda: posed.solids.push_out(x, v, x, posed.margin, 0.5 * posed.grid.dx))
        times["push_out_all"].append(ms)
        if not (torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])):
            raise SystemExit("the push-out of the near particles differs from testing them all")
    med = {k: statistics.median(v) for k, v in times.items()}
    result = {"scene": args.scene, "grid": list(scene.shape), "threads": args.threads, "repeat": args.repeat,
              "particles": len(x), "near_fraction": candidates, "ms": times, "median_ms": med,
              "baseline_over_face_velocity": med["baseline"] / med["face_velocity"],
              "push_out_all_over_near": med["push_out_all"] / med["push_out_near"],
              "gather_over_lookup": med["near_solids_gather"] / med["near_solids"]}
    print(f"{args.scene} {'x'.join(map(str, scene.shape))}: pose {med['pose']:.0f} ms, of which face velocities "
          f"{med['face_velocity']:.0f} ms; on every face {med['baseline']:.0f} ms "
          f"({result['baseline_over_face_velocity']:.1f}x), bit for bit the same")
    print(f"push-out of {len(x)} particles: near solids only {med['push_out_near']:.0f} ms (the test "
          f"{med['near_solids']:.0f} ms, {100 * candidates:.0f} % kept), every particle {med['push_out_all']:.0f} ms "
          f"({result['push_out_all_over_near']:.1f}x), bit for bit the same")
    print(f"the test's cell lookup compiled {med['near_solids']:.0f} ms, through the eager gather "
          f"{med['near_solids_gather']:.0f} ms ({result['gather_over_lookup']:.1f}x), bit for bit the same")
    return write_result(args.out, result)


if __name__ == "__main__":
    main()
