"""Writes the reproductions' edit sessions (scripts/reproduce/NAME_session.json) and head meshes.

A session holds what a user draws: screen strokes as pixels in the scene's camera (the paper's
viewpoint, ``liquidctl.reproduce.SCENES``), patches as a mesh and a 4×4 placement. The strokes are
authored here as world-space curves in the plane the user draws in and projected into that camera
(``liquidctl.camera.project``), so the JSON is what a user's mouse would have produced; nothing else
of the curve goes into the session. Run ``python scripts/reproduce/make_sessions.py`` after changing
a camera or a curve; the outputs are committed.
"""
from __future__ import annotations

import json
import re
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1]))

from liquidctl.camera import Camera, project  # noqa: E402
from liquidctl.reproduce import SCENES  # noqa: E402


def curve(points, n: int = 24) -> np.ndarray:
    """A smooth polyline through ``points`` (P, 3) m, resampled to n points (Catmull-Rom)."""
    p = np.asarray(points, dtype=np.float64)
    p = np.vstack([2 * p[0] - p[1], p, 2 * p[-1] - p[-2]])
    out = []
    segs = len(p) - 3
    for s in range(segs):
        p0, p1, p2, p3 = p[s:s + 4]
        for t in np.linspace(0, 1, max(2, n // segs), endpoint=s == segs - 1):
            out.append(0.5 * (2 * p1 + (-p0 + p2) * t + (2 * p0 - 5 * p1 + 4 * p2 - p3) * t * t
                              + (-p0 + 3 * p1 - 3 * p2 + p3) * t ** 3))
    return np.asarray(out)


def screen_stroke(name: str, frame: int, world, target: str = "free_surface", params=None) -> dict:
    cam = SCENES[name].camera
    px = project(Camera(**cam), curve(world))
    return {"frame": frame, "kind": "stroke", "target": target,
            "pixels": [[round(float(u), 1), round(float(v), 1)] for u, v in px], "camera": cam,
            "params": params or {}}


def washer() -> dict:
    # at 2/3 s the agitator has thrown the water against the partition; the stroke, drawn on the front
    # glass, pulls the surface beside the partition up and over it into the spin tub (Fig. 16)
    z = 0.16
    stroke = screen_stroke("washer", 20, [[0.5, 0.32, z], [0.6, 0.5, z], [0.7, 0.62, z], [0.8, 0.58, z],
                                          [0.88, 0.44, z]],
                           params={"window": 10, "width": 8.0, "ramp_slope": 2.0, "open_cells": 1.0,
                                   "f0": 0.2, "w_r": 0.001})
    return {"version": 1, "edits": [stroke]}


def lighthouse() -> dict:
    # at 1.4 s a wave crest nears the shore; one stroke in the vertical plane through the lighthouse
    # lifts the crest into a breaker that rises over the tower (Fig. 17)
    z = 1.6
    stroke = screen_stroke("lighthouse", 42, [[1.7, 0.24, z], [1.95, 0.38, z], [2.2, 0.52, z], [2.45, 0.6, z],
                                              [2.7, 0.58, z]],
                           params={"window": 15, "width": 12.0, "ramp_slope": 2.0, "open_cells": 1.0,
                                   "f0": 0.2, "w_r": 0.001})
    return {"version": 1, "edits": [stroke]}


def waterfall() -> dict:
    # the spill falls as a curtain past both lower boxes (the lip in sim/scenes/waterfall.toml); two
    # passes (Fig. 18): first a stroke bends the falling curtain into the middle box, then, on the
    # result, another pulls what falls below it into the bottom box. The second pass's window (4
    # frames) starts after the first's keyframe, so its re-simulation keeps what the first put there.
    # Whether a re-simulation carries a bend of this thin sheet turns on rounding (README, "What the
    # edits did"): these strokes were chosen in session 27, with the compiled CSG, among nine and three
    z = 0.4
    # the sheet is a cell or two thick: no opening (open_cells 0), or the stroke would find no main body
    thin = {"width": 6.0, "ramp_slope": 1.5, "open_cells": 0.0, "f0": 0.3, "w_r": 0.001}
    first = screen_stroke("waterfall", 38, [[0.63, 1.12, z], [0.74, 1.0, z], [0.87, 0.88, z], [0.97, 0.82, z]],
                          params=dict(thin, window=10))
    second = screen_stroke("waterfall", 48, [[0.63, 0.95, z], [0.6, 0.7, z], [0.5, 0.5, z], [0.35, 0.35, z]],
                           params=dict(thin, window=4))
    return {"version": 1, "edits": [first, second]}


def placement(scale: float, at, rotate_x_deg: float = 0.0) -> list:
    """4×4 transform: scale, then rotate about x, then move to ``at`` (m)."""
    a = np.radians(rotate_x_deg)
    R = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]]) * scale
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, at
    return [[round(float(c), 6) for c in row] for row in T]


def spirits() -> dict:
    # droplets fall from rest (sim/scenes/spirits.toml): at frame k a droplet released at height y0 is at
    # y0 − g t²/2, t = k/30 s. Two of them become heads while they fall (patches centred on them, about
    # their volume), then a face, looking up, rises from the pool's surface (Fig. 19)
    fps, g = 30.0, 9.81

    def fallen(y0, k):
        return y0 - 0.5 * g * (k / fps) ** 2

    params = {"window": 4, "open_cells": 1.0, "ramp_slope": 1.0}
    heads = [("heads/head_b.obj", 5, (0.7, 0.95, 0.4)), ("heads/head_c.obj", 8, (0.45, 1.35, 0.65))]
    edits = [{"frame": k, "kind": "patch", "mesh": mesh, "target": "free_surface",
              "transform": placement(0.12, [x, fallen(y0, k), z]), "params": params}
             for mesh, k, (x, y0, z) in heads]
    edits.append({"frame": 32, "kind": "patch", "mesh": "heads/face.obj", "target": "free_surface",
                  "transform": placement(0.22, [0.5, 0.12, 0.5], -90.0),
                  "params": {"window": 8, "open_cells": 1.0, "ramp_slope": 1.5}})
    return {"version": 1, "edits": edits}


SESSIONS = {"washer": washer, "lighthouse": lighthouse, "waterfall": waterfall, "spirits": spirits}


def main(names=None) -> None:
    for name in names or SESSIONS:
        path = HERE / f"{name}_session.json"
        text = json.dumps(SESSIONS[name](), indent=1)
        # one pixel pair (and one matrix row) per line: a session stays readable
        text = re.sub(r"\[\s+(-?[\d.e-]+),\s+(-?[\d.e-]+)\s+\]", r"[\1, \2]", text)
        text = re.sub(r"\[\s+(-?[\d.e-]+),\s+(-?[\d.e-]+),\s+(-?[\d.e-]+)\s+\]", r"[\1, \2, \3]", text)
        text = re.sub(r"\[\s+(-?[\d.e-]+),\s+(-?[\d.e-]+),\s+(-?[\d.e-]+),\s+(-?[\d.e-]+)\s+\]",
                      r"[\1, \2, \3, \4]", text)
        path.write_text(text + "\n")
        print(f"wrote {path}")


if __name__ == "__main__":
    main(sys.argv[1:])
