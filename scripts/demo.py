"""The main job end to end on a built-in default (``make demo``).

Simulates a small dam3d, applies scripts/demo_session.json (a stroke at
frame 16, a drag at frame 28), blends and re-simulates, and renders the
parent and the edited sequence side by side: demo/before_after.mp4,
demo/before_after_NNNNNN.png for the keyframes, and demo/timings.json.
It ends with a short guided high-res pass of the edited sequence (scale 2,
its first HIGHRES_FRAMES frames, about a minute on 2 cores): demo/highres/
(EXR level sets), demo/highres.mp4 and demo/highres_before_after.png (guide
left, high-res right; scripts/highres_figure.py).
"""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
HIGHRES_FRAMES = 6          # 64x32x32 fine cells at ~11 s a frame on 2 cores


def run(*args) -> float:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "liquidctl.cli", *map(str, args)], check=True)
    return time.perf_counter() - t0


def main(out: str = "demo", resolution: int = 32, frames: int = 40) -> None:
    out = Path(out)
    out.mkdir(exist_ok=True)
    parent, edited = out / "parent", out / "edited"
    times = {}
    if not (parent / "manifest.json").exists() or not json.loads((parent / "manifest.json").read_text())["complete"]:
        times["simulate_s"] = run("simulate", "dam3d", "--resolution", resolution, "--frames", frames,
                                  "--out", parent, "--resume")
    if edited.exists():
        shutil.rmtree(edited)                    # the demo's own previous output
    times["edit_s"] = run("edit", parent, ROOT / "scripts" / "demo_session.json", "--out", edited)
    report = json.loads((edited / "report.json").read_text())

    from liquidctl.edit import sequence_model
    from liquidctl.images import write_mp4, write_png
    from liquidctl.render import FrameRenderer
    from liquidctl.render_sequence import solid_mesh
    from liquidctl.surface import particle_phi
    from sim.sequence import Sequence

    t0 = time.perf_counter()
    seqs = [Sequence.open(parent), Sequence.open(edited)]
    _, model = sequence_model(seqs[0])
    grid = model.grid
    renderer = FrameRenderer(3, grid.size, solid_mesh=solid_mesh(model), width=640, height=400)
    keyframes = {e["frame"] for e in report["edits"]}

    def side_by_side():
        for k in range(seqs[0].frames_written):
            halves = []
            for s in seqs:
                x = s.read_frame(k)["x"]
                phi = particle_phi(grid, x)
                halves.append(renderer.render(x, phi=phi, dx=grid.dx))
            img = np.concatenate(halves, axis=1)
            if k in keyframes:
                write_png(out / f"before_after_{k:06d}.png", img)
            yield img

    try:
        write_mp4(out / "before_after.mp4", side_by_side(), fps=float(seqs[0].manifest["fps"]))
    finally:
        renderer.close()                         # Open3D aborts at exit while a pooled renderer holds geometry
    times["render_s"] = time.perf_counter() - t0
    hr = out / "highres"
    if hr.exists():
        shutil.rmtree(hr)                        # the demo's own previous output
    times["highres_s"] = run("highres", edited, "--scale", 2, "--frames", HIGHRES_FRAMES, "--out", hr)
    times["highres_render_s"] = run("render", hr, "--out", out / "highres.mp4", "--width", 640, "--height", 400)
    sys.path.insert(0, str(ROOT / "scripts"))
    from highres_figure import figure

    # the side-by-side renderer's size: Open3D aborts at exit once renderers of two sizes have existed
    write_png(out / "highres_before_after.png", figure(edited, hr, width=640, height=400))
    times["edits"] = [{k: e.get(k) for k in ("frame", "kind", "iterations", "solve_ms", "warp_ms", "blend_ms",
                                               "guided_ms", "resimulate_ms", "guided_distance_to_keyframe",
                                               "parent_distance_to_keyframe", "volume_change")}
                      for e in report["edits"]]
    (out / "timings.json").write_text(json.dumps(times, indent=2) + "\n")
    print(json.dumps(times, indent=2))
    print(f"wrote {out}/before_after.mp4 and the keyframes {sorted(keyframes)} as PNGs (parent left, edited right)")
    print(f"wrote {hr} ({HIGHRES_FRAMES} level sets at scale 2), {out}/highres.mp4 and "
          f"{out}/highres_before_after.png (guide left, high-res right)")


if __name__ == "__main__":
    main(*sys.argv[1:2])
