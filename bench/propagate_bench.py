"""Sequence-generation benchmark (§5): cost per frame of the preview (blended window)
and of the guided re-simulation, relative to a plain simulation of the same frames,
all timed in one run on the same sequence.

Writes bench/results/propagate.json. Usage: python bench/propagate_bench.py [--scene dam3d --resolution 32]
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from liquidctl.edit import edit_sequence, sequence_model  # noqa: E402
from liquidctl.guided import resimulate_window  # noqa: E402
from liquidctl.session import parse_session  # noqa: E402
from liquidctl.simulate import frame_state, simulate  # noqa: E402
from sim.sequence import atomic_write_json  # noqa: E402
from sim.flip import advance_to  # noqa: E402
from sim.scene import load_scene  # noqa: E402
from sim.sequence import Sequence  # noqa: E402

STROKE = {"dam3d": [[0.75, 0.2, 0.5], [0.85, 0.3, 0.5], [0.95, 0.4, 0.5], [1.05, 0.42, 0.5],
                    [1.15, 0.35, 0.5], [1.25, 0.22, 0.5]],
          "tank2d": [[0.35, 0.41], [0.42, 0.5], [0.5, 0.55], [0.58, 0.5], [0.65, 0.41]]}


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--scene", default="dam3d", choices=sorted(STROKE))
    ap.add_argument("--resolution", type=int, default=32)
    ap.add_argument("--frame", type=int, default=16)
    ap.add_argument("--window", type=int, default=10)
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "propagate.json"))
    args = ap.parse_args(argv)
    K, w = args.frame, args.window
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        scene = load_scene(args.scene).with_resolution(args.resolution).with_frames(K + 4)
        simulate(scene, tmp / "parent")
        seq = Sequence.open(tmp / "parent")
        _, model = sequence_model(seq)
        # plain simulation of the same window, frame by frame
        state = frame_state(seq, K - w)
        t0 = time.perf_counter()
        for j in range(K - w + 1, K + 1):
            state, _ = advance_to(state, model, j / scene.fps)
        plain_ms = (time.perf_counter() - t0) * 1e3 / w
        edit = {"frame": K, "kind": "stroke", "target": "free_surface", "points": STROKE[args.scene],
                "params": {"window": w}}
        session = parse_session({"version": 1, "edits": [edit]}, "bench", model, seq.frames_written)
        rep = edit_sequence(seq, session, tmp / "edited", "full")["edits"][0]
        # the guided window again, each guided frame followed by the plain simulation of the same
        # frame: their ratio per frame does not drift with the load of this shared machine
        replay = parse_session(json.loads((tmp / "edited" / "session.json").read_text()), "bench", model,
                               seq.frames_written)
        edit_sequence(seq, replay, tmp / "preview", "preview")
        targets = {j: frame_state(Sequence.open(tmp / "preview"), j).x for j in range(K - w + 1, K + 1)}
        ratios, mark = [], [time.perf_counter()]

        def interleave(j, _state, _stats):
            guided_s = time.perf_counter() - mark[0]
            t = time.perf_counter()
            advance_to(frame_state(seq, j - 1), model, j / scene.fps)
            ratios.append(guided_s / (time.perf_counter() - t))
            mark[0] = time.perf_counter()

        resimulate_window(model, lambda k: (frame_state(seq, k).x, frame_state(seq, k).v), targets, K - w, K,
                          float(scene.fps), write=interleave, open_cells=replay.edits[0].params.open_cells)
    result = {"scene": args.scene, "grid": list(scene.shape), "frame": K, "window": w,
              "plain_ms_per_frame": plain_ms,
              "preview_ms_per_frame": rep["blend_ms_per_frame"],
              "guided_ms_per_frame": rep["guided_ms_per_frame"],
              "preview_over_plain": rep["blend_ms_per_frame"] / plain_ms,
              "guided_over_plain": rep["guided_ms_per_frame"] / plain_ms,
              "guided_over_plain_interleaved_median": statistics.median(ratios),
              "solve_ms": rep["solve_ms"], "iterations": rep["iterations"],
              "guided_distance_to_keyframe": rep["guided_distance_to_keyframe"],
              "parent_distance_to_keyframe": rep["parent_distance_to_keyframe"]}
    print(f"{args.scene} {'x'.join(map(str, scene.shape))}, keyframe {K}, window {w}: plain simulation "
          f"{plain_ms:.0f} ms/frame; preview {rep['blend_ms_per_frame']:.0f} ms/frame "
          f"({result['preview_over_plain']:.2f}x); guided re-simulation {rep['guided_ms_per_frame']:.0f} ms/frame "
          f"({result['guided_over_plain']:.2f}x; frame by frame against the plain frame: median "
          f"{result['guided_over_plain_interleaved_median']:.2f}x); guided keyframe {rep['guided_distance_to_keyframe']:.2f} cells "
          f"from the edit (parent {rep['parent_distance_to_keyframe']:.2f})")
    atomic_write_json(Path(args.out), result)


if __name__ == "__main__":
    main()
