"""Does a drawing Open3D window stop the other Python threads of its process? (why gui.compute exists)

A worker thread counts small torch ops (one thread, 300 floats) for a few
seconds at a time, in turns: while the window idles and while it redraws every
tick. Lavapipe draws on one thread here (LP_NUM_THREADS=1), so a core is free
for the worker: if drawing only took CPU, the worker would keep its pace; it
slows down by the share of the time the draws hold the GIL.

Writes bench/results/gil.json. Run under a display (``xvfb-run -a python bench/gil_bench.py``).
"""
from __future__ import annotations

import json
import os
import statistics
import sys
import threading
import time
from pathlib import Path

os.environ.setdefault("LP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

PHASE_S = 2.0
ROUNDS = 3


def main() -> None:
    import open3d as o3d
    import open3d.visualization.gui as gui
    import torch
    from open3d.visualization import rendering

    torch.set_num_threads(1)
    app = gui.Application.instance
    app.initialize()
    w = app.create_window("gil_bench", 1280, 800)
    view = gui.SceneWidget()
    view.scene = rendering.Open3DScene(w.renderer)
    w.add_child(view)
    mesh = o3d.geometry.TriangleMesh.create_sphere(1.0, 200)
    mat = rendering.MaterialRecord()
    mat.shader = "defaultUnlit"
    view.scene.add_geometry("sphere", mesh, mat)
    view.setup_camera(60, view.scene.bounding_box, [0, 0, 0])
    phases = ["warm-up"] + ["idle", "draw"] * ROUNDS
    state = {"phase": phases[0], "rates": {"idle": [], "draw": []}, "draws": 0}
    x = torch.randn(300)

    def worker():
        for phase in phases:
            state["phase"] = phase
            n, t0 = 0, time.perf_counter()
            while time.perf_counter() - t0 < PHASE_S:
                (x * 2 + 1).sin().sum()
                n += 1
            if phase in state["rates"]:
                state["rates"][phase].append(n / PHASE_S)
        state["phase"] = "done"

    def tick():
        if state["phase"] == "draw":
            state["draws"] += 1
            view.force_redraw()
            return True
        if state["phase"] == "done":
            report(state)
            os._exit(0)          # Open3D's teardown crashes now and then; the result is written
        return False

    w.set_on_tick_event(tick)
    threading.Thread(target=worker, daemon=True).start()
    app.run()


def report(state) -> None:
    from sim.sequence import atomic_write_json

    idle, draw = (statistics.median(state["rates"][k]) for k in ("idle", "draw"))
    res = {"ops_per_s_idle": idle, "ops_per_s_drawing": draw, "drawing_over_idle": draw / idle,
           "draws": state["draws"], "draw_ms_mean": ROUNDS * PHASE_S * 1e3 / max(state["draws"], 1),
           "rounds": ROUNDS, "phase_s": PHASE_S, "lp_num_threads": os.environ["LP_NUM_THREADS"]}
    out = Path(__file__).resolve().parent / "results" / "gil.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out, res)
    print(json.dumps(res, indent=1), flush=True)


if __name__ == "__main__":
    main()
