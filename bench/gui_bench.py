"""Editor responsiveness benchmark (issue 6): the real window under Xvfb, driven with xdotool.

The frame is a resting 3D tank sized so that its §6 downsampling (the
preview set the window draws first) has ~20k particles. Measured from the
window's own trace (LIQUIDCTL_GUI_TRACE):

- mouse release → first preview drawn, for a surface stroke (S) drawn
  across the tank; the frame was preprocessed while the tool was picked,
  as an animator's pause on a frame gives it time to;
- mouse release → the whole frame post-warped and shown;
- playback frame time (Space, a few seconds);
- the longest gap between two ticks of the UI thread while a job (solve,
  preprocessing, accept) runs, against the longest gap while nothing runs;
- offscreen, at the view's size: the frame's surface drawn with the lit shader
  and tone mapping (``liquidctl render``'s look) against the window's baked
  unlit shading (no post-processing, shadow or ambient-occlusion pass), and an
  empty scene, also with Open3D's shadow and ambient-occlusion passes on.

Baseline timed in the same run: the same edit (same camera and pixels)
solved without a window (``gui.actions.solve``, preprocessing done first),
so the window's overhead shows as a ratio.

With ``--lod both`` the window part runs twice on the same frames, first
always drawing the full surface (LIQUIDCTL_GUI_LOD=0), then with the
level-of-detail surface while the view moves or a job runs (issue 13 §4), and
reports both (``window_full_only`` / ``window_lod``); ``--no-headless`` skips
the headless baseline.

Writes bench/results/gui.json. Usage: python bench/gui_bench.py [--resolution 74] [--lod on|off|both]
"""
from __future__ import annotations

import argparse
import json
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gui import actions as act  # noqa: E402
from gui import state as S  # noqa: E402
from gui.driver import Window, have_display_tools, start_xvfb  # noqa: E402
from liquidctl.camera import Camera, project  # noqa: E402
from liquidctl.simulate import simulate  # noqa: E402
from sim.scene import load_scene  # noqa: E402
from sim.sequence import atomic_write_json  # noqa: E402

#: a stroke across the tank's surface (y = 0.4 m), raised in the middle (world metres)
STROKE = [[0.3, 0.4, 0.5], [0.4, 0.43, 0.5], [0.5, 0.46, 0.5], [0.6, 0.43, 0.5], [0.7, 0.4, 0.5]]


def densify(pts, steps: int = 4) -> np.ndarray:
    t = np.asarray(pts, float)
    out = [t[0]]
    for a, b in zip(t[:-1], t[1:]):
        out += [a + (b - a) * s for s in np.linspace(0, 1, steps + 1)[1:]]
    return np.array(out)


def headless(seq: Path, frame: int, stroke: dict) -> dict:
    """The same edit without a window: preprocessing, then solve → preview → full warp (ms)."""
    p = act.project(seq)
    t0 = time.perf_counter()
    prep = act.prepare(p.model, p.frame_x(frame))
    t1 = time.perf_counter()
    e = S.PendingEdit("stroke", "free_surface", frame, stroke["camera"], pixels=stroke["pixels"],
                      points=stroke["points"], drawing=False)
    fin = act.finalize_edit(e, p.model, prep.frame, p.seq.frames_written)
    t2 = time.perf_counter()
    seen = {}
    out = act.solve(p.model, prep, fin, on_preview=lambda pts, rep: seen.setdefault("t", time.perf_counter()))
    t3 = time.perf_counter()
    act.frame_view(p.model, out.x)
    t4 = time.perf_counter()
    return {"prepare_ms": (t1 - t0) * 1e3, "controls_ms": (t2 - t1) * 1e3,
            "preview_ms": (seen["t"] - t1) * 1e3, "warped_ms": (t3 - t1) * 1e3,
            "shown_ms": (t4 - t1) * 1e3, "iterations": out.report["iterations"],
            "particles": int(len(prep.x)), "preview_particles": int(len(prep.preview))}


def render_costs(seq: Path, frame: int, width: int, height: int, repeats: int = 5) -> dict:
    """Offscreen draw time (ms, median, read-back included) of the frame's surface with the lit shader and
    tone mapping (what ``liquidctl render`` draws) against the window's unlit baked shading without
    post-processing, and of an empty scene (the fixed cost of a frame and its read-back), at the
    window's MSAA samples (gui.loop.SAMPLES); the level-of-detail surface also at 4 samples."""
    from open3d.visualization import rendering

    from gui import scene_view as sv
    from gui.loop import SAMPLES
    from liquidctl.camera import default_camera
    from liquidctl.render import WATER_RGB

    p = act.project(seq)
    view = act.frame_view(p.model, p.frame_x(frame))
    cam = default_camera(3, p.size, width, height)
    r = rendering.OffscreenRenderer(width, height)
    r.scene.set_background(sv.background())
    r.scene.set_lighting(rendering.Open3DScene.LightingProfile.NO_SHADOWS, np.array([-0.35, -1.0, -0.55], np.float32))
    lit = rendering.MaterialRecord()
    lit.shader, lit.base_color, lit.base_roughness, lit.base_reflectance = "defaultLit", (*WATER_RGB, 1.0), 0.25, 0.6
    cases = {"lit_tone_mapped": (True, sv.surface(view.mesh, 3, p.size, "ghost"), lit),  # "ghost": unshaded mesh
             "baked_unlit": (False, sv.surface(view.mesh, 3, p.size), sv.materials(3)["water"]),
             "baked_unlit_lod": (False, sv.surface(sv.lod_mesh(view.mesh), 3, p.size), sv.materials(3)["water"]),
             "empty": (False, None, None),
             "empty_shadow_ao": (False, None, None)}   # the passes the window dropped (session 18) left on
    out = {}
    for name, (pp, mesh, mat) in cases.items():
        r.scene.clear_geometry()
        r.scene.view.set_post_processing(pp)
        passes = pp or name == "empty_shadow_ao"      # the window's 3D view has neither pass (gui.display)
        r.scene.view.set_shadowing(passes)
        r.scene.view.set_ambient_occlusion(passes)
        if mesh is not None:
            r.scene.add_geometry("liquid", mesh, mat)
        r.setup_camera(cam.fov_deg, np.asarray(cam.target, np.float32), np.asarray(cam.eye, np.float32),
                       np.asarray(cam.up, np.float32))
        # at the window's MSAA samples, and the level-of-detail surface also at Open3D's default 4
        for samples, key in [(SAMPLES, name)] + ([(4, name + "_4_samples")] if name == "baked_unlit_lod" else []):
            r.scene.view.set_sample_count(samples)
            r.render_to_image()                              # the first frame compiles shaders
            ts = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                r.render_to_image()
                ts.append((time.perf_counter() - t0) * 1e3)
            out[key + "_ms"] = statistics.median(ts)
    out["samples"] = SAMPLES
    out["triangles"], out["triangles_lod"] = len(view.mesh[1]), len(sv.lod_mesh(view.mesh)[1])
    return out


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--resolution", type=int, default=74)
    ap.add_argument("--play-seconds", type=float, default=6.0)
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "gui.json"))
    ap.add_argument("--trace", help="keep the window's JSON-lines trace here")
    ap.add_argument("--lod", choices=("on", "off", "both"), default="on")
    ap.add_argument("--no-headless", action="store_true")
    args = ap.parse_args(argv)
    if not have_display_tools():
        sys.exit("gui_bench: needs Xvfb, xdotool and ImageMagick (make system)")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        seq = tmp / "tank"
        t0 = time.perf_counter()
        simulate(load_scene("tank3d").with_resolution(args.resolution).with_frames(4), seq)
        sim_s = time.perf_counter() - t0
        runs = {}
        xvfb, display = start_xvfb()
        try:
            for lod in (("0", "1") if args.lod == "both" else ("1",) if args.lod == "on" else ("0",)):
                name = f"bench-lod{lod}"
                win = Window(display, [seq, "--session", tmp / f"s{lod}.json"], tmp, name,
                             env={"LIQUIDCTL_GUI_LOD": lod})
                try:
                    runs[lod] = drive(win, args.play_seconds)
                finally:
                    win.kill()
                    if args.trace:
                        shutil.copy(win.trace_path, f"{args.trace}.{name}")
        finally:
            xvfb.terminate()
            xvfb.wait(10)
        res = runs.get("1", runs.get("0"))
        if len(runs) == 2:
            res = dict(runs["1"], window_full_only={k: v for k, v in runs["0"].items() if k not in ("stroke",)})
        base = None if args.no_headless else headless(seq, res["frame"], res.pop("stroke"))
        res.pop("stroke", None)
        vw, vh = res.pop("view_size")
        res.get("window_full_only", {}).pop("view_size", None)
        res["offscreen_draw"] = dict(render_costs(seq, res["frame"], vw, vh), width=vw, height=vh)
    res.update(simulate_s=sim_s, resolution=args.resolution, lod=args.lod, headless=base)
    if base is not None:
        res.update(window_over_headless_preview=res["release_to_preview_ms"] / base["preview_ms"],
                   window_over_headless_shown=res["release_to_shown_ms"] / base["shown_ms"])
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(Path(args.out), res)
    print(json.dumps(res, indent=1))


def drive(win: Window, play_seconds: float) -> dict:
    win.wait("view", new=False)
    win.key("End")
    frame = win.wait("frame_loaded", lambda e: e["why"] == "view" and e["frame"] > 0, timeout=300)["frame"]
    win.key("s")
    prep = win.wait("prepared", timeout=300)
    time.sleep(2.0)                                     # idle: the baseline stall
    cam = Camera(**win.wait("view", new=False)["camera"])
    vx, vy = win.layout["view"][:2]
    px = project(cam, densify(STROKE))
    win.drag([(int(round(vx + u)), int(round(vy + v))) for u, v in px])
    done = win.wait("stroke_done")
    if not done["ok"]:
        raise SystemExit(f"gui_bench: the stroke was refused: {win.events()[-3:]}")
    drawn = win.wait("preview_drawn", timeout=300)
    solved = win.wait("solved", timeout=300)
    shown = solved["since_release_ms"]
    time.sleep(1.0)
    win.key("space")
    time.sleep(play_seconds)
    win.key("space")
    time.sleep(0.5)
    win.key("ctrl+q")
    win.close(120)
    summary = [e for e in win.events() if e["event"] == "summary"][-1]
    plays = [e["interval_ms"] for e in win.events() if e["event"] == "play_frame"]
    loads = [e["ms"] for e in win.events() if e["event"] == "frame_loaded"]
    st = summary["stalls"]
    return {
        "frame": frame, "particles": prep["particles"], "preview_particles": prep["preview"],
        "prepare_in_window_ms": prep["ms"],
        "release_to_preview_ms": drawn["since_release_ms"], "release_to_shown_ms": shown,
        "iterations": solved["report"]["iterations"], "solve_ms": solved["report"]["solve_ms"],
        "playback_frames": len(plays),
        "playback_frame_ms_median": statistics.median(plays) if plays else None,
        "playback_frame_ms_max": max(plays) if plays else None,
        "frame_load_ms_median": statistics.median(loads) if loads else None,
        "longest_stall_busy_ms": st["max_busy_ms"], "longest_stall_idle_ms": st["max_idle_ms"],
        "ticks_over_100ms_busy": st["count_over_100ms_busy"], "busy_ticks": st["busy_ticks"],
        "longest_main_thread_callback_ms": st.get("max_callback_ms"),
        "stroke": {"camera": done["camera"], "pixels": done["pixels"], "points": done["points"]},
        "view_size": win.layout["view"][2:],
    }


if __name__ == "__main__":
    main()
