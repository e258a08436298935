"""Edit sessions (JSON, docs/formats.md): a list of edits, validated on load, applied in frame order.

``{"version": 1, "edits": [{"frame": K, "kind": "stroke"|"drag"|"patch"|"velocity", ...}]}``.
Validation raises :class:`SessionError` naming the file, the edit and the
field, so the CLI can answer in one line with exit code 2.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, fields
from pathlib import Path

import torch

from sim.flip import Model
from sim.scene import MIN_CELLS

from .errors import SessionError
from .keyframe import EditParams, design_dx, design_model

TARGETS = ("free_surface", "boundary", "medial")
KINDS = ("stroke", "drag", "patch", "velocity")
SOLVED = ("stroke", "drag", "patch")         # the kinds designed by the keyframe solve (Algorithm 1)
VELOCITY_PARAMS = ("radius", "restore", "restore_tol", "open_cells")    # the params a velocity edit reads (the rest are the solve's)
MAX_REGION = 10_000            # points of a velocity edit's region (its distance is a loop over the segments)
SCREEN_ONLY = ("width", "depth_alpha")       # the extrusion of a lifted 3D stroke (§4, Fig. 15)
INTEGERS = ("n_a", "n_bases", "window", "warp_steps", "max_iter", "restore", "design_resolution")
# (low, high, low is allowed) of every parameter; docs/formats.md lists them. The upper bounds keep the work
# of one edit bounded (n_a, warp_steps, max_iter are loops; width scales the lifted patch).
RANGES = {"f0": (0.0, 100.0, False), "width": (0.0, 64.0, False), "depth_alpha": (0.0, 100.0, False),
          "epsilon": (0.0, 32.0, False), "gtol": (0.0, 1.0, False),
          "w_r": (0.0, 1e6, True), "w_l": (0.0, 1e6, True), "w_a": (0.0, 1e6, True), "ramp_slope": (0.0, 3.0, True),
          "n_a": (1, 1000, True), "n_bases": (1, 1000, True), "window": (1, 100_000, True),
          "warp_steps": (1, 1000, True), "max_iter": (1, 10_000, True), "restore": (0, 100_000, True),
          "restore_tol": (0.0, 32.0, False), "open_cells": (0.0, 32.0, True), "plateau": (0.0, 1.0, True), "radius": (0.0, 64.0, False),
          "design_resolution": (0, 100_000, True)}
EDIT_KEYS = {"stroke": {"target", "points", "pixels", "camera"}, "drag": {"from", "to", "camera"},
             "patch": {"mesh", "transform", "target"}, "velocity": {"region", "velocity", "camera"}}
COMMON_KEYS = {"frame", "kind", "params"}
SOLVED_KEYS = {"solution"}     # a velocity edit has no solve, so no solution
MAX_IMAGE = 16384              # camera width/height, pixels
STROKE_BYTES = 32              # per pair of control samples: the dense neighbour search of eq. 9


@dataclass
class Edit:
    """One validated edit; positions are world coordinates (m)."""

    frame: int
    kind: str
    params: EditParams
    target: str | None = None
    points: list | None = None          # stroke: world points
    pixels: list | None = None          # stroke: screen points, with ``camera``
    camera: dict | None = None          # eye, target, up, fov_deg, width, height
    source: list | None = None          # drag "from" (world point, or pixel with ``camera``)
    dest: list | None = None            # drag "to"
    mesh: str | None = None             # patch: mesh file (resolved against the session's folder)
    transform: list | None = None       # patch: 4×4 placement
    region: list | None = None          # velocity: brushed world points (with ``camera``: ``pixels`` instead)
    velocity: list | None = None        # velocity: the target velocity (m/s, world axes)
    solution: dict | None = None
    raw: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        """The edit as the user wrote it, plus its solution (which records every parameter it used)."""
        out = dict(self.raw)
        if self.mesh is not None:
            out["mesh"] = self.mesh             # resolved, so the saved session works from its new folder
        if self.solution is not None:
            out["solution"] = dict(self.solution, params=self.params.as_dict())
        return out


@dataclass
class Session:
    edits: list[Edit]
    source: str = "<session>"

    def to_json(self) -> dict:
        return {"version": 1, "edits": [e.to_json() for e in self.edits]}

    def in_frame_order(self) -> list[tuple[int, Edit]]:
        """(index in the file, edit), sorted by frame; edits of one frame keep the file's order."""
        return sorted(enumerate(self.edits), key=lambda ie: ie[1].frame)

    def save(self, path) -> None:
        from sim.sequence import atomic_write_json
        atomic_write_json(Path(path), self.to_json())


def _domain(size) -> str:
    """The domain [0, size] (m) as a message shows it: ``[0, 2] x [0, 1] m``."""
    return " x ".join(f"[0, {float(c):g}]" for c in size) + " m"


def _points(src, where, value, dim, model: Model | None, min_count: int, check_solids: bool = True):
    if not isinstance(value, list) or len(value) < min_count:
        raise SessionError(src, where, f"needs at least {min_count} point(s) of {dim} coordinates")
    for i, p in enumerate(value):
        if (not isinstance(p, list) or len(p) != dim or
                not all(isinstance(c, (int, float)) and not isinstance(c, bool) and math.isfinite(c) for c in p)):
            raise SessionError(src, f"{where}[{i}]", f"must be {dim} finite numbers, got {p!r}")
    if model is not None:
        pts = torch.tensor(value, dtype=torch.float64)
        size = torch.tensor(model.grid.size, dtype=torch.float64)
        out = ((pts < 0) | (pts > size)).any(dim=1)
        if bool(out.any()):
            i = int(out.nonzero()[0])
            raise SessionError(src, f"{where}[{i}]", f"{value[i]} is outside the domain {_domain(model.grid.size)}")
        inside = model.solids.obstacles_sdf(pts) < 0
        if check_solids and bool(inside.any()):
            i = int(inside.nonzero()[0])
            raise SessionError(src, f"{where}[{i}]", f"{value[i]} is inside a solid")
    return value


def _camera(src, where, cam) -> dict:
    if not isinstance(cam, dict):
        raise SessionError(src, where, "must be an object with eye, target, up, fov_deg, width, height")
    out = {}
    for key in ("eye", "target", "up"):
        v = cam.get(key)
        if (not isinstance(v, list) or len(v) != 3 or
                not all(isinstance(c, (int, float)) and not isinstance(c, bool) and math.isfinite(c) for c in v)):
            raise SessionError(src, f"{where}.{key}", f"must be 3 finite numbers, got {v!r}")
        out[key] = [float(c) for c in v]
    fov = cam.get("fov_deg", 45.0)
    if isinstance(fov, bool) or not isinstance(fov, (int, float)) or not 1 <= fov <= 170:
        raise SessionError(src, f"{where}.fov_deg", f"must be in [1, 170] degrees, got {fov!r}")
    out["fov_deg"] = float(fov)
    for key in ("width", "height"):
        v = cam.get(key)
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise SessionError(src, f"{where}.{key}", f"must be a positive integer, got {v!r}")
        out[key] = v
    for key in ("width", "height"):
        if out[key] > MAX_IMAGE:
            raise SessionError(src, f"{where}.{key}", f"must be at most {MAX_IMAGE}, got {out[key]}")
    if math.dist(out["eye"], out["target"]) == 0:
        raise SessionError(src, f"{where}.eye", "must differ from target")
    import numpy as np
    fwd = np.subtract(out["target"], out["eye"])
    up = np.asarray(out["up"])
    if np.linalg.norm(up) == 0:
        raise SessionError(src, f"{where}.up", "must not be zero")
    if np.linalg.norm(np.cross(fwd, up)) <= 1e-6 * np.linalg.norm(fwd) * np.linalg.norm(up):
        raise SessionError(src, f"{where}.up", "is parallel to the view direction (target - eye)")
    return out


def _pixels(src, where, value, cam: dict, min_count: int) -> list:
    if not isinstance(value, list) or len(value) < min_count:
        raise SessionError(src, where, f"needs at least {min_count} pixel(s) [u, v]")
    for i, p in enumerate(value):
        if (not isinstance(p, list) or len(p) != 2 or
                not all(isinstance(c, (int, float)) and not isinstance(c, bool) and math.isfinite(c) for c in p)):
            raise SessionError(src, f"{where}[{i}]", f"must be [u, v], got {p!r}")
        if not (0 <= p[0] <= cam["width"] - 1 and 0 <= p[1] <= cam["height"] - 1):
            raise SessionError(src, f"{where}[{i}]", f"{p} is outside the {cam['width']}x{cam['height']} image")
    return value


def parse_params(src, where, raw, kind: str | None = None) -> EditParams:
    """An edit's ``params`` object; an unknown name is refused listing the ones an edit of ``kind`` takes."""
    if raw is None:
        return EditParams()
    if not isinstance(raw, dict):
        raise SessionError(src, where, "must be an object")
    known = {f.name for f in fields(EditParams)}
    values = {}
    for k, v in raw.items():
        if k not in known:
            takes = VELOCITY_PARAMS if kind == "velocity" else known - {"radius"} if kind else known
            raise SessionError(src, f"{where}.{k}", f"unknown parameter; known: {', '.join(sorted(takes))}")
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise SessionError(src, f"{where}.{k}", f"must be a finite number, got {v!r}")
        lo, hi, closed = RANGES.get(k, (0.0, 1e6, True))
        if k in INTEGERS:
            if int(v) != v or not lo <= v <= hi:
                raise SessionError(src, f"{where}.{k}", f"must be an integer in [{lo}, {hi}], got {v!r}")
            v = int(v)
        elif not ((lo <= v if closed else lo < v) and v <= hi):
            raise SessionError(src, f"{where}.{k}", f"must be in {'[' if closed else '('}{lo:g}, {hi:g}], got {v!r}")
        values[k] = float(v) if k not in INTEGERS else v
    return EditParams(**values)


def check_design_grid(src, where, params: EditParams, model: Model) -> None:
    """A design grid coarser than the simulation's, with the cells every grid needs on each axis."""
    n = max(model.grid.shape)
    if params.design_resolution >= n:
        raise SessionError(src, where, f"must be below the sequence's {n} cells along its longest axis "
                           f"(0: design on the sequence's grid), got {params.design_resolution}")
    shape = design_model(model, params).grid.shape
    if min(shape) < MIN_CELLS:
        raise SessionError(src, where, f"gives a {'x'.join(map(str, shape))} design grid; every axis needs at "
                           f"least {MIN_CELLS} cells")


def parse_session(obj, source: str = "<session>", model: Model | None = None, n_frames: int | None = None,
                  fps: float | None = None) -> Session:
    """Validate a parsed session. With ``model``/``n_frames``, positions and frames are checked too.

    Points are checked against the solids at the pose of their edit's frame (time frame / ``fps``);
    without ``fps`` a scene whose solids move has its points checked against the domain only."""
    src = source
    if not isinstance(obj, dict):
        raise SessionError(src, "session", "must be a JSON object")
    unknown = sorted(set(obj) - {"version", "edits"})
    if unknown:                                        # first: a misspelt "version" is what to fix
        raise SessionError(src, unknown[0], "unknown key; a session has version and edits")
    if obj.get("version") != 1:
        raise SessionError(src, "version", f"must be 1, got {obj.get('version')!r}")
    edits_raw = obj.get("edits")
    if not isinstance(edits_raw, list) or not edits_raw:
        raise SessionError(src, "edits", "must be a non-empty list")
    dim = model.grid.dim if model is not None else None
    edits = []
    for i, e in enumerate(edits_raw):
        w = f"edits[{i}]"
        if not isinstance(e, dict):
            raise SessionError(src, w, "must be an object")
        frame = e.get("frame")
        if isinstance(frame, bool) or not isinstance(frame, int):
            raise SessionError(src, f"{w}.frame", f"must be an integer, got {frame!r}")
        if frame < 0 or (n_frames is not None and frame >= n_frames):
            raise SessionError(src, f"{w}.frame", f"{frame} is out of range 0..{(n_frames or 1) - 1}")
        kind = e.get("kind")
        if kind not in KINDS:
            raise SessionError(src, f"{w}.kind", f"must be one of {', '.join(KINDS)}, got {kind!r}")
        known_keys = COMMON_KEYS | EDIT_KEYS[kind] | (SOLVED_KEYS if kind in SOLVED else set())
        unknown = sorted(set(e) - known_keys)
        if unknown:
            raise SessionError(src, f"{w}.{unknown[0]}", f"unknown field of a {kind} edit; known: "
                               f"{', '.join(sorted(known_keys))}")
        params = parse_params(src, f"{w}.params", e.get("params"), kind)
        if isinstance(e.get("params"), dict):
            for k in e["params"]:
                if kind == "velocity" and k not in VELOCITY_PARAMS:
                    raise SessionError(src, f"{w}.params.{k}", "does not apply to a velocity edit (it has no "
                                       f"solve); its params: {', '.join(VELOCITY_PARAMS)}")
                if kind != "velocity" and k == "radius":
                    raise SessionError(src, f"{w}.params.{k}", "applies to velocity edits only")
        if model is not None and params.design_resolution:
            check_design_grid(src, f"{w}.params.design_resolution", params, model)
        if isinstance(e.get("params"), dict) and "window" in e["params"] and params.window > frame:
            raise SessionError(src, f"{w}.params.window", f"{params.window} reaches before the sequence start "
                               f"(frame {frame} has {frame} frames before it)")
        d = dim if dim is not None else 3
        edit = Edit(frame, kind, params, raw={k: v for k, v in e.items() if k != "solution"})
        posed, solid_check = model, True
        if model is not None and model.solids.moving:
            posed, solid_check = (model.at(frame / fps), True) if fps else (model, False)
        if kind == "stroke":
            if e.get("target") not in TARGETS:
                raise SessionError(src, f"{w}.target", f"must be one of {', '.join(TARGETS)}, got {e.get('target')!r}")
            edit.target = e["target"]
            for k in SCREEN_ONLY:
                if d == 2 and isinstance(e.get("params"), dict) and k in e["params"]:
                    raise SessionError(src, f"{w}.params.{k}", "applies to 3D screen strokes only; a 2D stroke "
                                                               "is its points")
            if "pixels" in e:
                if d != 3:
                    raise SessionError(src, f"{w}.pixels", "screen strokes are for 3D scenes; give world \"points\" in 2D")
                edit.camera = _camera(src, f"{w}.camera", e.get("camera"))
                edit.pixels = _pixels(src, f"{w}.pixels", e["pixels"], edit.camera, 2)
            elif "points" not in e:
                raise SessionError(src, f"{w}.points", "missing (give world \"points\", or \"pixels\" and \"camera\")")
            else:
                edit.points = _points(src, f"{w}.points", e["points"], d, posed, 2, solid_check)
            if dim is not None and edit.points is not None:
                p = torch.tensor(edit.points, dtype=torch.float64)
                length = float((p[1:] - p[:-1]).norm(dim=1).sum())
                if length <= 0:
                    raise SessionError(src, f"{w}.points", "the stroke has zero length")
                _stroke_memory(src, f"{w}.points", length / design_dx(model, edit.params) + len(edit.points))
            if dim is not None and edit.pixels is not None:
                _stroke_memory(src, f"{w}.pixels", _lifted_cells(edit.camera, edit.pixels, model, edit.params)
                               * edit.params.width)
        elif kind == "velocity":
            _velocity_edit(src, w, e, edit, d, posed, fps)
        elif kind == "drag":
            for key in ("from", "to"):
                if key not in e:
                    raise SessionError(src, f"{w}.{key}", "missing")
            if "camera" in e:             # screen drag: from/to are pixels
                if d != 3:
                    raise SessionError(src, f"{w}.camera", "screen drags are for 3D scenes; give world points in 2D")
                edit.camera = _camera(src, f"{w}.camera", e["camera"])
                edit.source = _pixels(src, f"{w}.from", [e["from"]], edit.camera, 1)[0]
                edit.dest = _pixels(src, f"{w}.to", [e["to"]], edit.camera, 1)[0]
            else:
                edit.source = _points(src, f"{w}.from", [e["from"]], d, posed, 1, solid_check)[0]
                edit.dest = _points(src, f"{w}.to", [e["to"]], d, posed, 1, solid_check)[0]
        else:
            if d != 3:
                raise SessionError(src, f"{w}.kind", "mesh patches are for 3D scenes")
            mesh = e.get("mesh")
            if not isinstance(mesh, str) or not mesh:
                raise SessionError(src, f"{w}.mesh", "must name an OBJ, PLY or STL file")
            path = Path(mesh) if Path(mesh).is_absolute() else Path(src).parent / mesh
            if not path.is_file() and e.get("solution") is None:      # a solved patch replays from θ alone
                raise SessionError(src, f"{w}.mesh", f"no such file: {path}")
            edit.mesh = str(path)
            T = e.get("transform", [[1.0 if i == j else 0.0 for j in range(4)] for i in range(4)])
            if (not isinstance(T, list) or len(T) != 4 or
                    not all(isinstance(r, list) and len(r) == 4 and
                            all(isinstance(c, (int, float)) and not isinstance(c, bool) and math.isfinite(c) for c in r)
                            for r in T)):
                raise SessionError(src, f"{w}.transform", "must be a 4x4 matrix of finite numbers")
            edit.transform = T
            if model is not None and path.is_file():
                _check_patch_placement(src, w, path, T, model, design_dx(model, edit.params))
            edit.target = e.get("target", "free_surface")
            if edit.target not in TARGETS:
                raise SessionError(src, f"{w}.target", f"must be one of {', '.join(TARGETS)}")
        sol = e.get("solution")
        if sol is not None:
            th = sol.get("theta") if isinstance(sol, dict) else None
            if not isinstance(th, list) or not th or not all(isinstance(r, list) for r in th):
                raise SessionError(src, f"{w}.solution.theta", "must be a list of basis parameter rows")
            _check_theta(src, f"{w}.solution.theta", th, dim)
            if "params" in sol:     # replay with exactly the parameters the solve used
                edit.params = parse_params(src, f"{w}.solution.params", sol["params"], kind)
                if model is not None and edit.params.design_resolution:
                    check_design_grid(src, f"{w}.solution.params.design_resolution", edit.params, model)
            edit.solution = {k: v for k, v in sol.items() if k != "params"}
        edits.append(edit)
    return Session(edits, src)


def _velocity_edit(src, w: str, e: dict, edit: Edit, d: int, model: Model | None, fps: float | None) -> None:
    """A velocity edit's ``region`` (world points, or pixels with ``camera`` in 3D) and ``velocity``
    (d finite m/s; with a model and fps, at most the domain's longest side per frame, so the resumed
    simulation's CFL sub-steps stay bounded)."""
    if "region" not in e:
        raise SessionError(src, f"{w}.region", "missing (the brushed points: world points, or pixels with a camera)")
    region = e["region"]
    if isinstance(region, list) and len(region) > MAX_REGION:
        raise SessionError(src, f"{w}.region", f"has {len(region)} points; at most {MAX_REGION}")
    if "camera" in e:
        if d != 3:
            raise SessionError(src, f"{w}.camera", "screen regions are for 3D scenes; give world points in 2D")
        edit.camera = _camera(src, f"{w}.camera", e["camera"])
        edit.pixels = _pixels(src, f"{w}.region", region, edit.camera, 1)
    else:
        # a brushed point may graze a solid (the brush sweeps over the liquid beside it); only the domain is checked
        edit.region = _points(src, f"{w}.region", region, d, model, 1, check_solids=False)
    vel = e.get("velocity")
    if vel is None:
        raise SessionError(src, f"{w}.velocity", f"missing (the target velocity: {d} numbers, m/s)")
    if (not isinstance(vel, list) or len(vel) != d or
            not all(isinstance(c, (int, float)) and not isinstance(c, bool) and math.isfinite(c) for c in vel)):
        raise SessionError(src, f"{w}.velocity", f"must be {d} finite numbers (m/s), got {vel!r}")
    if model is not None and fps:
        cap = max(model.grid.size) * fps
        speed = math.sqrt(sum(c * c for c in vel))
        if speed > cap:
            raise SessionError(src, f"{w}.velocity", f"{speed:.4g} m/s crosses the whole domain in under a frame "
                               f"(at most {cap:.4g} m/s)")
    edit.velocity = [float(c) for c in vel]


def _stroke_memory(src, where, samples: float) -> None:
    """Refuse a stroke whose control samples (one a cell along it) would not fit in memory."""
    from sim.limits import memory_problem

    problem = memory_problem(STROKE_BYTES * samples * samples, f"a stroke of ~{samples:.3g} samples")
    if problem:
        raise SessionError(src, where, problem)


def _lifted_cells(cam: dict, pixels: list, model: Model, params: EditParams) -> float:
    """Upper bound on a screen stroke's length once lifted, in design cells: its pixel length at the
    depth of the farthest domain corner (rays through neighbouring pixels diverge linearly with depth)."""
    import numpy as np

    px = np.asarray(pixels, dtype=np.float64)
    px_len = float(np.linalg.norm(np.diff(px, axis=0), axis=1).sum())
    size = np.asarray(model.grid.size, dtype=np.float64)
    corners = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], dtype=np.float64) * size
    depth = float(np.linalg.norm(corners - np.asarray(cam["eye"]), axis=1).max())
    focal = 0.5 * cam["height"] / math.tan(math.radians(cam["fov_deg"]) / 2)
    return px_len * depth / focal / design_dx(model, params) + len(pixels)


def _check_patch_placement(src, w, path: Path, T: list, model: Model, remesh_h: float) -> None:
    """The placed patch must lie in the domain (within a cell), as stroke points must, and its vertices
    remeshed at the design grid's cell ``remesh_h`` (m; about one per remesh_h² of area) must fit in memory."""
    import numpy as np

    from sim.limits import memory_problem

    from .patches import PatchError, read_mesh

    try:
        V, F = read_mesh(path)
    except PatchError as e:
        raise SessionError(src, f"{w}.mesh", e.message) from None
    Tm = np.asarray(T, dtype=np.float64)
    W = V @ Tm[:3, :3].T + Tm[:3, 3]
    h = model.grid.dx
    size = np.asarray(model.grid.size, dtype=np.float64)
    out = ((W < -h) | (W > size + h)).any(axis=1)
    if out.any():
        i = int(np.argmax(out))
        raise SessionError(src, f"{w}.transform", f"places vertex {i} of {path.name} at "
                           f"{np.round(W[i], 4).tolist()}, outside the domain {_domain(size)}")
    if len(F):
        tri = W[F]
        area = float(np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum() / 2)
        verts = 2 * area / (math.sqrt(3) / 2 * remesh_h * remesh_h) + len(V)
        problem = memory_problem(verts * 64 * 1024, f"the remeshed patch (~{verts:.3g} vertices)")
        if problem:
            raise SessionError(src, f"{w}.transform", problem)


def _check_theta(src, where, th: list, dim: int | None) -> None:
    """A stored solution: rows of n_params(dim) finite numbers (centre, axis, wind, f; cells)."""
    from .basis import n_params

    k = n_params(dim) if dim is not None else None
    if len(th) > RANGES["n_bases"][1]:
        raise SessionError(src, where, f"has {len(th)} rows; at most {RANGES['n_bases'][1]} bases")
    for r, row in enumerate(th):
        if (k is not None and len(row) != k) or not all(isinstance(c, (int, float)) and not isinstance(c, bool) for c in row):
            raise SessionError(src, f"{where}[{r}]", f"must be {k} numbers for a {dim}D basis, got {len(row)}")
        if not all(math.isfinite(c) and abs(c) < 1e6 for c in row):
            raise SessionError(src, f"{where}[{r}]", "has a non-finite or absurd value")


def load_session(path, model: Model | None = None, n_frames: int | None = None, fps: float | None = None) -> Session:
    path = Path(path)
    try:
        obj = json.loads(path.read_text())
    except FileNotFoundError:
        raise SessionError(path, "file", "no such file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise SessionError(path, "file", f"cannot read: {e}") from None
    except json.JSONDecodeError as e:
        raise SessionError(path, "json", f"malformed JSON: {e}") from None
    return parse_session(obj, str(path), model, n_frames, fps)
