"""What one window frame costs on this machine's renderer, whatever the editor does (issue 13 §4).

A window of the editor's size and layout (3D view, a side panel of the editor's sliders, the same
sizes as gui.loop lays out) redraws at every tick for a few seconds; the gaps between ticks are
what the editor's own stall figure (``bench/gui_bench.py``) measures. Cases, each in its own
process on a new Xvfb:

- ``no_view``: the 3D view hidden (the panel and the window's composition only);
- ``empty_view``: the 3D view drawing an empty scene;
- ``lod_surface`` / ``full_surface``: it drawing the benchmark tank's level-of-detail / full surface
  (gui_bench's frame: tank3d at 74 cells, 1.3M particles), with the editor's materials and samples;

each idle and with one core kept busy (a busy-loop process: what a solve in the editor's solver
process, one torch thread, takes of the two cores). The baseline timed in the same run is
``no_view``: what is left over it is the 3D view's share.

Writes bench/results/window_floor.json. Usage: python bench/window_floor_bench.py [--seconds 4]
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

CASES = ("no_view", "empty_view", "lod_surface", "full_surface")
STARTUP_S = 1.5        # not counted: Filament compiles its shaders in the first frames (as gui.loop)


def child(case: str, mesh_npz: str, seconds: float) -> None:
    """The window (runs under Xvfb); prints one JSON line of its tick gaps (ms)."""
    import open3d as o3d
    import open3d.visualization.gui as gui
    import open3d.visualization.rendering as rendering

    from gui import scene_view as sv
    from gui import state as S
    from gui.loop import SAMPLES
    from liquidctl.camera import default_camera

    app = gui.Application.instance
    app.initialize()
    win = app.create_window("window floor", 1280, 800)
    em = win.theme.font_size
    view = gui.SceneWidget()
    view.scene = rendering.Open3DScene(win.renderer)
    view.scene.set_background(sv.background())
    view.scene.show_axes(False)
    view.scene.set_lighting(rendering.Open3DScene.LightingProfile.NO_SHADOWS,
                            np.array([-0.35, -1.0, -0.55], np.float32))
    v = view.scene.view
    v.set_post_processing(False)        # as the editor's 3D view (gui.display)
    v.set_shadowing(False)
    v.set_ambient_occlusion(False)
    v.set_sample_count(SAMPLES)
    d = np.load(mesh_npz)
    size = tuple(float(s) for s in d["size"])
    if case in ("lod_surface", "full_surface"):
        key = "lod" if case == "lod_surface" else "full"
        view.scene.add_geometry("liquid", sv.surface((d[key + "_v"], d[key + "_t"]), 3, size),
                                sv.materials(3)["water"])
    lo, hi = np.zeros(3), np.array(size)
    cam = default_camera(3, size, 928, 696)             # the editor's first view of a 3D sequence
    view.setup_camera(cam.fov_deg, o3d.geometry.AxisAlignedBoundingBox(lo, hi), ((lo + hi) / 2).astype(np.float32))
    view.look_at(*(np.asarray(c, np.float32) for c in (cam.target, cam.eye, cam.up)))
    panel = gui.ScrollableVert(0.3 * em, gui.Margins(0.5 * em, 0.5 * em, 0.5 * em, 0.5 * em))
    grid = gui.VGrid(2, 0.25 * em)
    for spec in S.PARAMS:
        grid.add_child(gui.Label(spec.label))
        s = gui.Slider(gui.Slider.INT if spec.integer else gui.Slider.DOUBLE)
        s.set_limits(spec.lo, spec.hi)
        grid.add_child(s)
    panel.add_child(grid)
    bar = gui.Vert(0.2 * em, gui.Margins(0.5 * em, 0.25 * em, 0.5 * em, 0.25 * em))
    bar.add_child(gui.Slider(gui.Slider.INT))
    bar.add_child(gui.Label("frame - / -"))
    win.add_child(view)
    win.add_child(bar)
    win.add_child(panel)
    view.visible = case != "no_view"

    def layout(ctx):
        r = win.content_rect                  # the editor's layout (gui.loop._on_layout)
        pw = int(min(max(22 * em, 0.25 * r.width), 0.45 * r.width))
        bh = int(bar.calc_preferred_size(ctx, gui.Widget.Constraints()).height)
        vw, vh = max(1, r.width - pw), max(1, r.height - bh)
        view.frame = gui.Rect(r.x, r.y, vw, vh)
        bar.frame = gui.Rect(r.x, r.y + vh, vw, bh)
        panel.frame = gui.Rect(r.x + vw, r.y, pw, r.height)
        sizes["view"] = [vw, vh]

    sizes: dict = {}
    gaps: list = []
    clock = {"first": None, "last": None, "done": False}

    def tick():
        now = time.perf_counter()
        if clock["first"] is None:
            clock["first"] = now
        if clock["last"] is not None and now - clock["first"] > STARTUP_S:
            gaps.append((now - clock["last"]) * 1e3)
        clock["last"] = now
        if now - clock["first"] > STARTUP_S + seconds and not clock["done"]:
            clock["done"] = True
            app.post_to_main_thread(win, win.close)     # (quitting inside a tick crashes Open3D 0.20)
        return True                                     # redraw at every tick

    win.set_on_layout(layout)
    win.set_on_tick_event(tick)
    app.run()
    print(json.dumps({"ticks": len(gaps), "max_ms": max(gaps), "p90_ms": float(np.percentile(gaps, 90)),
                      "median_ms": statistics.median(gaps), "view": sizes.get("view")}), flush=True)


def tank_meshes(out: Path) -> dict:
    """gui_bench's frame (tank3d at 74 cells, its last frame): the full and level-of-detail surfaces."""
    from gui import actions as act
    from gui import scene_view as sv
    from liquidctl.simulate import simulate
    from sim.scene import load_scene

    seq = out.parent / "tank"
    simulate(load_scene("tank3d").with_resolution(74).with_frames(4), seq)
    p = act.project(seq)
    view = act.frame_view(p.model, p.frame_x(p.seq.frames_written - 1))
    lod = sv.lod_mesh(view.mesh)
    np.savez(out, full_v=view.mesh[0], full_t=view.mesh[1], lod_v=lod[0], lod_t=lod[1], size=np.array(p.size))
    return {"particles": int(len(p.frame_x(0))), "triangles": int(len(view.mesh[1])), "triangles_lod": int(len(lod[1]))}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "window_floor.json"))
    ap.add_argument("--child", nargs=2, metavar=("CASE", "MESH_NPZ"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        return child(args.child[0], args.child[1], args.seconds)

    from gui.driver import have_display_tools, start_xvfb
    from sim.sequence import atomic_write_json

    if not have_display_tools():
        sys.exit("window_floor_bench: needs Xvfb (make system)")
    res: dict = {"seconds": args.seconds}
    with tempfile.TemporaryDirectory() as tmp:
        npz = Path(tmp) / "meshes.npz"
        res["frame"] = tank_meshes(npz)
        for load in ("idle", "one_core_busy"):
            busy = None if load == "idle" else subprocess.Popen([sys.executable, "-c", "while True: pass"])
            try:
                for case in CASES:
                    xvfb, display = start_xvfb()
                    try:
                        r = subprocess.run([sys.executable, __file__, "--seconds", str(args.seconds),
                                            "--child", case, str(npz)], env=dict(os.environ, DISPLAY=display),
                                           capture_output=True, text=True, timeout=300)
                    finally:
                        xvfb.terminate()
                        xvfb.wait(10)
                    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("{")]
                    if r.returncode != 0 or not lines:
                        sys.exit(f"window_floor_bench: the {case} window failed (exit {r.returncode}): "
                                 f"{r.stderr.strip().splitlines()[-1:]}")
                    res.setdefault(load, {})[case] = json.loads(lines[-1])
                    print(f"{load:14s} {case:13s} " + " ".join(f"{k} {v:.1f}" for k, v in res[load][case].items()
                                                            if k.endswith("_ms")), flush=True)
            finally:
                if busy is not None:
                    busy.kill()
                    busy.wait()
    for load in ("idle", "one_core_busy"):
        base = res[load]["no_view"]["max_ms"]
        res[load]["view_share_of_longest_ms"] = {c: res[load][c]["max_ms"] - base for c in CASES[1:]}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(Path(args.out), res)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
