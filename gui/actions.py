"""What the editor's actions do, as plain functions on liquidctl/ (no window, no Open3D GUI).

Every number the editor shows comes from a call here into liquidctl/ or
sim/: frames from :class:`sim.sequence.Sequence`, the keyframe solve from
:mod:`liquidctl.keyframe`, the preview from its ``warp`` of the downsampled
particles (:func:`liquidctl.preprocess.downsample`), accepting from
:func:`liquidctl.edit.edit_sequence`, sessions from :mod:`liquidctl.session`.
The only arithmetic of its own is the camera: turning view pixels into rays
and the SceneWidget's matrices into a :class:`liquidctl.camera.Camera`.

Edits are kept as the session JSON ``liquidctl edit`` replays
(docs/formats.md); an edit accepted in the window writes the same sequence
that replaying the saved session writes.
"""
from __future__ import annotations

import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from liquidctl.camera import Camera
from sim.scene import Scene, SceneError, load_scene
from sim.sequence import Sequence, SequenceError

from .state import ARROW_GAIN, PendingEdit, param_overrides


class GuiInputError(ValueError):
    """Input the editor refuses; the message goes to the status line."""


class Cancelled(Exception):
    """Raised from a progress callback to stop a long job (edit_sequence cleans up after itself)."""


# ----------------------------------------------------------------------------- opening things
def classify(target: str):
    """``("sequence", path)``, ``("session", path)`` or ``("scene", Scene)``; raises the liquidctl error.

    A path to a sequence directory or its ``manifest.json`` is a sequence, a
    ``.json`` file a session, anything else a scene name or ``.toml`` file.
    """
    p = Path(target)
    if p.name == "manifest.json" and p.is_file():
        p = p.parent
    if p.is_dir():
        Sequence.open(p)                               # SequenceError when it is not one
        return "sequence", p
    if p.suffix == ".json":
        if not p.is_file():
            raise SequenceError(p, "file", "no such file")
        return "session", p
    return "scene", load_scene(target)                 # SceneError for anything else


@dataclass
class Project:
    """An open sequence with its scene and model (frames read on demand)."""

    path: Path
    seq: Sequence
    scene: Scene
    model: object

    @property
    def dim(self) -> int:
        return self.model.grid.dim

    @property
    def size(self) -> tuple:
        return tuple(float(s) for s in self.model.grid.size)

    def model_at(self, i: int):
        """The model posed at frame i's time (moving solids where they are then; the keyframe designer,
        the preprocessing and the warp must see them there, as `liquidctl edit` does)."""
        return self.model.at(i / float(self.scene.fps))

    def frame_x(self, i: int) -> np.ndarray:
        """Frame i's positions (N, d) float32 metres (re-reading the manifest if the frame is new)."""
        if i >= self.seq.frames_written:
            self.seq = Sequence.open(self.path)
        return np.ascontiguousarray(self.seq.read_frame(i)["x"])

    def frame_xv(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Frame i's positions and velocities: (N, d) float32 metres, (N, d) float32 m/s."""
        if i >= self.seq.frames_written:
            self.seq = Sequence.open(self.path)
        f = self.seq.read_frame(i)
        return np.ascontiguousarray(f["x"]), np.ascontiguousarray(f["v"])


_projects: dict[str, Project] = {}
_projects_lock = threading.Lock()


def project(path) -> Project:
    """The (cached) :class:`Project` of a sequence directory; raises SequenceError / SceneError."""
    from liquidctl.edit import sequence_model

    key = str(Path(path).resolve())
    with _projects_lock:
        p = _projects.get(key)
    if p is None:
        seq = Sequence.open(path)
        scene, model = sequence_model(seq)
        p = Project(Path(path), seq, scene, model)
        with _projects_lock:
            _projects[key] = p
    return p


def refresh(path) -> Project:
    """Re-read a sequence's manifest (while a simulation writes it)."""
    p = project(path)
    p.seq = Sequence.open(p.path)
    return p


def make_work_dir(session_path: str | None, hint: str = "edits") -> Path:
    """A new directory for what the editor writes: next to the session, else in the temp dir.

    Never an existing directory: ``NAME.gui``, ``NAME.gui-2``, … next to the
    session file, or a fresh ``liquidctl-gui-*`` temp directory.
    """
    if session_path:
        sp = Path(session_path).resolve()
        base = sp.parent / f"{sp.stem}.gui"
        for i in range(1, 1000):
            cand = base if i == 1 else base.with_name(f"{base.name}-{i}")
            try:
                cand.mkdir(parents=True)
                return cand
            except FileExistsError:
                continue
    return Path(tempfile.mkdtemp(prefix=f"liquidctl-gui-{hint}-"))


def new_out(work_dir, stem: str) -> Path:
    """A path in ``work_dir`` that does not exist yet (``stem-001``, ``stem-002``, …)."""
    for i in range(1, 100000):
        p = Path(work_dir) / f"{stem}-{i:03d}"
        if not p.exists() and not any(Path(work_dir).glob(f".{p.name}.partial-*")):
            return p
    raise RuntimeError("no free output name")


# ----------------------------------------------------------------------------- camera
def camera_from_view(model_matrix, projection, width: int, height: int, centre) -> Camera:
    """The :class:`Camera` of an Open3D view: camera-to-world ``model_matrix`` (4, 4) (OpenGL: the camera
    looks down its −z), ``projection`` (4, 4), the view's size in pixels, and a point (m) whose depth
    places ``target`` on the optical axis."""
    M = np.asarray(model_matrix, dtype=np.float64)
    P = np.asarray(projection, dtype=np.float64)
    eye = M[:3, 3]
    fwd = -M[:3, 2] / np.linalg.norm(M[:3, 2])
    up = M[:3, 1] / np.linalg.norm(M[:3, 1])
    fov = float(np.degrees(2.0 * np.arctan(1.0 / P[1, 1])))
    depth = float(np.dot(np.asarray(centre, dtype=np.float64) - eye, fwd))
    target = eye + fwd * (depth if depth > 1e-6 else 1.0)
    return Camera(tuple(map(float, eye)), tuple(map(float, target)), tuple(map(float, up)), fov,
                  int(width), int(height))


def pixel_rays(cam: Camera, pixels) -> tuple[np.ndarray, np.ndarray]:
    """Rays through view pixels (P, 2) (``project``'s convention): origins (P, 3), unit directions (P, 3)."""
    px = np.atleast_2d(np.asarray(pixels, dtype=np.float64))
    right, up, fwd = cam.basis()
    f = cam.focal_px
    a = (px[:, 0] + 0.5 - 0.5 * cam.width) / f
    b = (0.5 * cam.height - 0.5 - px[:, 1]) / f
    d = a[:, None] * right + b[:, None] * up + fwd
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.broadcast_to(np.asarray(cam.eye, np.float64), d.shape).copy(), d


def pixels_to_plane(cam: Camera, pixels, point, normal) -> np.ndarray:
    """Where the rays through ``pixels`` meet the plane through ``point`` with ``normal``: (P, 3) m."""
    o, d = pixel_rays(cam, pixels)
    n = np.asarray(normal, dtype=np.float64)
    denom = d @ n
    denom = np.where(np.abs(denom) < 1e-12, 1e-12, denom)
    t = ((np.asarray(point, dtype=np.float64) - o) @ n) / denom
    return o + t[:, None] * d


def pixels_to_world(cam: Camera, pixels, dim: int, size) -> np.ndarray:
    """View pixels → world points used for drawing (and for the edit in 2D): (P, dim) m.

    2D: the z = 0 plane, returning (x, y). 3D: the plane through the domain
    centre facing the camera — a stand-in while the stroke is drawn; the
    solve lifts 3D strokes onto the liquid with :mod:`liquidctl.lift`
    (:func:`finalize_edit`), and uses this plane only if that module is absent.
    """
    if dim == 2:
        return pixels_to_plane(cam, pixels, (0, 0, 0), (0, 0, 1))[:, :2]
    centre = np.asarray(size, dtype=np.float64) / 2
    return pixels_to_plane(cam, pixels, centre, cam.basis()[2])


def clip_to_domain(points: np.ndarray, size) -> np.ndarray:
    """Points clamped into the domain box [0, size] (a stroke may overshoot the walls)."""
    return np.clip(np.asarray(points, dtype=np.float64), 0.0, np.asarray(size, dtype=np.float64))


# ----------------------------------------------------------------------------- edits as session JSON
def read_patch(path) -> tuple[np.ndarray, np.ndarray]:
    """A patch file as it is, for placing it: (vertices (V, 3), faces (F, 3)); raises GuiInputError."""
    from liquidctl.patches import PatchError, read_mesh

    try:
        return read_mesh(Path(path).expanduser().resolve())
    except PatchError as err:
        raise GuiInputError(str(err)) from None


def patch_anchor(cam: Camera, view, size) -> np.ndarray:
    """Where a new patch goes: the liquid surface under the view's centre (the first hit of that ray
    on ``view.mesh``, a FrameView's surface), else the middle of the domain. (3,) metres."""
    from liquidctl.lift import RayScene

    centre = np.asarray(size, dtype=np.float64) / 2
    if view is None or view.mesh is None:
        return centre
    o, d = pixel_rays(cam, [[0.5 * (cam.width - 1), 0.5 * (cam.height - 1)]])
    t, _ = RayScene({"liquid": view.mesh}).intersect(o, d)
    return o[0] + t[0] * d[0] if np.isfinite(t[0]) else centre


def edit_object(e: PendingEdit, size) -> dict:
    """The session JSON of an edit in progress, world-point form (docs/formats.md).

    Points are clamped into the domain; a stroke's points inside solids are
    dropped (the session refuses both). A patch is its mesh file and 4×4 transform.
    """
    obj = {"frame": int(e.frame), "kind": e.kind}
    if e.kind == "patch":
        obj.update(mesh=e.patch.mesh, transform=e.patch.transform().round(9).tolist(), target=e.target)
        return _with_params(obj, e)
    pts = clip_to_domain([p for p in e.points if p is not None], size).round(6)
    if e.kind == "velocity":             # world form (2D): the brushed region or the press point, the arrow × gain
        vel = (np.asarray(pts[-1], np.float64) - pts[0]) * ARROW_GAIN
        region = clip_to_domain(e.region_points, size).round(6) if e.region_points else pts[:1]
        obj.update(region=region.tolist(), velocity=vel.round(6).tolist())
        return _with_params(obj, e)
    if e.kind == "stroke":
        obj.update(target=e.target, points=pts.tolist())
    else:
        obj.update({"from": pts[0].tolist(), "to": pts[-1].tolist()})
    return _with_params(obj, e)


def _with_params(obj: dict, e: PendingEdit) -> dict:
    """``obj`` with the edit's ``params`` (those that differ from the defaults), if any."""
    params = param_overrides(e.params, e.frame, e.kind)
    return dict(obj, params=params) if params else obj


def drop_in_solids(obj: dict, model) -> dict:
    if obj.get("kind") != "stroke" or "points" not in obj:
        return obj
    pts = torch.tensor(obj["points"], dtype=torch.float64)
    keep = model.solids.obstacles_sdf(pts) >= 0
    return dict(obj, points=[p for p, k in zip(obj["points"], keep.tolist()) if k])


def check_edit(obj: dict, model, n_frames: int, source: str = "edit", fps: float | None = None):
    """Validate one edit as the session parser does: its :class:`liquidctl.session.Edit` (with ``fps``,
    also the checks that need the frame time: solids at the edit's pose, a velocity's upper bound).

    Raises :class:`GuiInputError` with the parser's message.
    """
    from liquidctl.session import SessionError, parse_session

    try:
        return parse_session({"version": 1, "edits": [obj]}, source, model, n_frames, fps).edits[0]
    except SessionError as err:
        where = err.where.replace("edits[0].", "").replace("edits[0]", "edit")
        raise GuiInputError(f"{where}: {err.message}") from None


def lift_module():
    """``liquidctl.lift`` when it is there (3D screen strokes), else None."""
    try:
        from liquidctl import lift
    except ImportError:
        return None
    return lift if hasattr(lift, "lift_stroke") and hasattr(lift, "lift_drag") else None


def controls(edit, model, frame, source: str = "edit") -> list:
    """The edit's control particles, as ``liquidctl edit`` builds them (:func:`liquidctl.edit.controls_for`:
    world points directly, screen input lifted with liquidctl.lift). Raises GuiInputError."""
    import inspect

    from liquidctl.edit import controls_for
    from liquidctl.session import SessionError

    lift = lift_module()
    errors = (SessionError, ValueError) + ((lift.LiftError,) if lift is not None else ())
    try:
        if "h" in inspect.signature(controls_for).parameters:        # the world-points-only version
            return controls_for(edit, model.grid.dx)
        return controls_for(edit, model, frame, 0, source)
    except errors as err:
        where = getattr(err, "where", getattr(err, "field", ""))
        msg = getattr(err, "message", str(err))
        raise GuiInputError(f"{where.replace('edits[0].', '')}: {msg}" if where else msg) from None


def screen_object(e: PendingEdit) -> dict:
    """The session JSON of a 3D edit as drawn on the screen: ``pixels`` (or ``from``/``to`` pixels) + ``camera``."""
    cam = dict(e.camera)
    px = np.asarray([p for p in e.pixels if p is not None], dtype=np.float64)
    px = np.clip(px, 0, [cam["width"] - 1, cam["height"] - 1]).round(3)
    obj = {"frame": int(e.frame), "kind": e.kind, "camera": cam}
    if e.kind == "stroke":
        obj.update(target=e.target, pixels=px.tolist())
    else:
        obj.update({"from": px[0].tolist(), "to": px[-1].tolist()})
    return _with_params(obj, e)


@dataclass
class Finalized:
    """An edit ready to solve: its session JSON, the parsed Edit, its controls, and the
    control points (world metres, (P, d)) to draw, or None. A velocity edit has no controls
    (None): ``lifted`` is its region (world metres, (M, d)) and ``arrow`` (2, d) the arrow from the
    region's point to where it points, at the liquid's depth in 3D."""

    obj: dict
    edit: object
    controls: list | None
    lifted: np.ndarray | None
    arrow: np.ndarray | None = None


def velocity_arrow(e: PendingEdit, model, frame) -> tuple[np.ndarray, np.ndarray]:
    """A velocity arrow as drawn → (region points (R, d) m, arrow (2, d) m); its velocity is
    ``(arrow[1] − arrow[0]) · ARROW_GAIN`` m/s.

    2D: the world points of the press and the release; the region is the brushed points, else the
    press point. 3D: pixels are lifted to their ray's first hit on the liquid surface (the surface
    ``liquidctl edit`` lifts the region's pixels to: :func:`liquidctl.lift.ray_scene` of the
    preprocessed ``frame``): the brushed region's pixels (those whose ray meets a solid or nothing
    first are left out, as the session's lift does), else the press pixel; the arrow lies in the
    plane facing the camera through the press point's hit (with a brushed region: through the
    region's centroid), so it is measured at the depth of the liquid it moves. Raises GuiInputError
    when no region pixel's ray meets the liquid first.
    """
    px = [p for p in e.pixels if p is not None]
    if model.grid.dim == 2:
        pts = clip_to_domain([p for p in e.points if p is not None], model.grid.size)
        region = clip_to_domain(e.region_points, model.grid.size) if e.region_points else pts[:1]
        return region, np.stack([pts[0], pts[-1]])
    from liquidctl.lift import LIQUID, first_hit, frame_rays

    cam = Camera(**e.camera)
    brushed = bool(e.region_pixels)
    o, d = pixel_rays(Camera(**e.region_camera) if brushed else cam, e.region_pixels if brushed else [px[0]])
    t, name = first_hit(frame_rays(model, frame), o, d)
    on = np.asarray([n == LIQUID for n in name])
    if not on.any():
        raise GuiInputError("region: no brushed pixel's ray meets the liquid first: brush on the liquid" if brushed
                            else "region: the press point's ray does not meet the liquid first: press on the liquid")
    hits = o[on] + t[on, None] * d[on]
    if not brushed:
        end = pixels_to_plane(cam, [px[-1]], hits[0], cam.basis()[2])[0]
        return hits, np.stack([hits[0], end])
    arrow = pixels_to_plane(cam, [px[0], px[-1]], hits.mean(0), cam.basis()[2])
    return hits, np.stack(arrow)


def finalize_velocity(e: PendingEdit, model, frame, n_frames: int, fps: float | None = None) -> Finalized:
    """A velocity arrow → its session JSON (2D: world ``region``; 3D: the brushed pixels, else the press
    pixel, as ``region`` + their ``camera``, lifted again by ``liquidctl edit``) with ``velocity`` = arrow · ARROW_GAIN, checked by
    the session parser (``fps``: the speed bound). Raises GuiInputError."""
    region, arrow = velocity_arrow(e, model, frame)
    vel = ((arrow[1] - arrow[0]) * ARROW_GAIN).round(6)
    if model.grid.dim == 3:
        cam = dict(e.region_camera if e.region_pixels else e.camera)
        px = np.clip(np.asarray(e.region_pixels or e.pixels[:1], np.float64), 0,
                     [cam["width"] - 1, cam["height"] - 1]).round(3)
        obj = _with_params({"frame": int(e.frame), "kind": "velocity", "camera": cam, "region": px.tolist(),
                            "velocity": vel.tolist()}, e)
    else:
        obj = dict(edit_object(e, model.grid.size), velocity=vel.tolist())
    edit = check_edit(obj, model, n_frames, fps=fps)
    return Finalized(obj, edit, None, region, arrow)


def finalize_edit(e: PendingEdit, model, frame, n_frames: int, fps: float | None = None,
                  design=None) -> Finalized:
    """Turn the drawn edit into session JSON and its controls (in the cells of ``design``, the model of
    the grid ``frame`` was preprocessed on, :attr:`Prepared.design`; default ``model``, the sequence's).

    2D: the world points as drawn. 3D: the screen form (``pixels`` + ``camera``)
    when the session format takes it, lifted by ``liquidctl edit``'s own
    code; else, with liquidctl.lift, lifted here and stored as world points
    (the curve for a stroke, the two ends for a drag); without liquidctl.lift,
    the points on the plane through the domain centre facing the camera
    (:func:`pixels_to_world`). A velocity arrow: :func:`finalize_velocity` (``fps`` bounds its speed).
    """
    if e.kind == "velocity":
        return finalize_velocity(e, model, frame, n_frames, fps)
    dm = design or model
    h = dm.grid.dx
    obj = drop_in_solids(edit_object(e, model.grid.size), model)
    if model.grid.dim == 3 and e.camera and e.kind != "patch":
        screen = screen_object(e)
        try:
            edit = check_edit(screen, model, n_frames)
        except GuiInputError:
            edit = None                              # this session format cannot hold screen input
        if edit is not None:
            ctrls = controls(edit, dm, frame)
            return Finalized(screen, edit, ctrls, ctrls[0].points.numpy() * h)
        lift = lift_module()
        if lift is not None:
            cam = Camera(**e.camera)
            px = [p for p in e.pixels if p is not None]
            try:
                if e.kind == "drag":
                    src, dst = lift.lift_drag(cam, px[0], px[-1], dm, frame)
                    obj = dict(obj, **{"from": (src.numpy() * h).round(6).tolist(),
                                       "to": (dst.numpy() * h).round(6).tolist()})
                else:
                    from liquidctl.session import SessionError, parse_params

                    try:
                        params = parse_params("edit", "params", obj.get("params"))
                    except SessionError as err:
                        raise GuiInputError(f"{err.where}: {err.message}") from None
                    detail = lift.lift_stroke_detail(cam, px, dm, frame, e.target, params.width,
                                                     params.depth_alpha)
                    obj = drop_in_solids(dict(obj, points=clip_inside(detail.curve.numpy() * h,
                                                                      model.grid.size).round(6).tolist()), model)
            except lift.LiftError as err:
                raise GuiInputError(f"{err.field}: {err.message}") from None
    edit = check_edit(obj, model, n_frames)
    ctrls = controls(edit, dm, frame)
    lifted = ctrls[0].points.numpy() * h if model.grid.dim == 3 else None
    return Finalized(obj, edit, ctrls, lifted)


def clip_inside(points: np.ndarray, size) -> np.ndarray:
    """The points of a curve that lie inside the domain box."""
    p = np.asarray(points, dtype=np.float64)
    inside = ((p >= 0) & (p <= np.asarray(size, dtype=np.float64))).all(1)
    return p[inside]


# ----------------------------------------------------------------------------- frames for display
@dataclass
class FrameView:
    """Display data of one frame: particles (N, d) m and the liquid surface (vertices (V, 3) m,
    triangles (T, 3)) or None. ``geometry`` caches what the window built from them (its scene
    objects, keyed by the view toggles), so a worker can build it before the frame is shown."""

    x: np.ndarray
    mesh: tuple | None
    geometry: dict = field(default_factory=dict)


def frame_view(model, x: np.ndarray, surface: bool = True) -> FrameView:
    """The level set of the particles (sim.levelset) meshed as liquidctl.render draws it."""
    from liquidctl.surface import liquid_mesh_3d, liquid_region_2d, particle_phi

    x = np.ascontiguousarray(x, dtype=np.float32)
    mesh = None
    if surface and len(x):
        grid = model.grid
        phi = particle_phi(grid, x)
        mesh = (liquid_mesh_3d if grid.dim == 3 else liquid_region_2d)(phi, grid.dx)
    return FrameView(x, mesh)


# ----------------------------------------------------------------------------- solving
@dataclass
class Prepared:
    """A keyframe ready for solves: particles, :class:`liquidctl.preprocess.Frame`, preview set, and the
    particles' velocities (N, d) m/s when given (velocity edits need them)."""

    x: torch.Tensor
    frame: object
    preview: torch.Tensor
    v: torch.Tensor | None = None
    design: object = None             # the model of the design grid ``frame`` is on (None: the sequence's)


def preparation(kind: str | None, params: dict) -> tuple[int, float]:
    """What the frame of an edit of ``kind`` (or the tool in hand) with the panel's ``params`` is
    prepared with: (design resolution, opening radius in cells), :func:`prepare`'s last two arguments.
    A velocity arrow has no keyframe solve, so no design grid; every kind has the opening."""
    from liquidctl.keyframe import EditParams

    design = 0 if kind == "velocity" else int(params.get("design_resolution", 0))
    return design, float(params.get("open_cells", EditParams().open_cells))


def prepare(model, x: np.ndarray, factor: int = 2, v: np.ndarray | None = None,
            design_resolution: int = 0, open_cells: float | None = None) -> Prepared:
    """Preprocess a keyframe (§4, opening radius ``open_cells`` cells, default the edit's default) and
    downsample it for the preview (§6); with ``design_resolution``, on that design grid
    (:func:`liquidctl.keyframe.design_frame`), the preview downsampled from the design set.
    Raises GuiInputError for a design grid the session would refuse."""
    from liquidctl.keyframe import EditParams, design_frame
    from liquidctl.preprocess import downsample
    from liquidctl.session import SessionError, check_design_grid

    params = EditParams(design_resolution=design_resolution,
                        open_cells=EditParams.open_cells if open_cells is None else float(open_cells))
    if design_resolution:
        try:
            check_design_grid("edit", "params.design_resolution", params, model)
        except SessionError as err:
            raise GuiInputError(f"{err.where}: {err.message}") from None
    xt = torch.from_numpy(np.ascontiguousarray(x))
    design, fr = design_frame(model, xt, params)          # fr.x: the design set
    lift = lift_module()
    if lift is not None and model.grid.dim == 3:
        lift.frame_rays(design, fr)           # built here, before the stroke: its release then only casts rays
    warm_node_ramp(design, xt.device)
    vt = None if v is None else torch.from_numpy(np.ascontiguousarray(v))
    return Prepared(xt, fr, downsample(design, fr.x, fr.phi, factor=factor), vt, None if design is model else design)


def warm_node_ramp(model, device) -> None:
    """Compute the ramp at the grid's nodes for the default ramp width (:func:`liquidctl.deform.node_ramp`)
    with the frame's preprocessing, so the first preview of a solve does not wait for it (~40 ms of
    CSG distances at the editor benchmark's 74-cell tank)."""
    from liquidctl.basis import BasisField
    from liquidctl.deform import node_ramp
    from liquidctl.keyframe import EditParams

    field = BasisField(model.solids, model.grid.dx, model.grid.dim, epsilon=EditParams().epsilon)
    for dtype in (torch.float32, torch.float64):       # the previews' V, then the replayed frame's
        node_ramp(field, model.grid, dtype, device)


@dataclass
class SolveOutcome:
    obj: dict                         # the edit's session JSON, with "solution" when it succeeded
    solution: dict | None
    report: dict
    x: np.ndarray | None              # the post-warped frame (N, d) m (the solver process sends it meshed instead)
    lifted: np.ndarray | None


SOLUTION_REPORT = ("iterations", "objective_before", "objective_after", "gradient_norm", "status")


#: Seconds between the previews a running solve draws (each costs a warp of the preview set).
PREVIEW_EVERY_S = 0.3
#: RK4 steps of the previews drawn while LM runs (the last preview and the frame take the edit's
#: ``warp_steps``): on the editor benchmark's stroke 4 steps are within 0.0013 cells of 10 (largest
#: displacement 1.7 cells) in two thirds of the time
PREVIEW_WARP_STEPS = 4


class _Superseded(Exception):
    """A newer solve of the same edit was queued: this one stops at its next LM step."""


def solve(model, prep: Prepared, fin: Finalized, on_preview=None, stale=lambda: False) -> SolveOutcome | None:
    """Algorithm 1 for one edit: optimise the bases, warp the preview set (``on_preview(points, report)``),
    then post-warp the whole frame. Returns None when ``stale()`` says a newer solve superseded it.

    While LM runs, the preview set is warped by the current θ after its first accepted step and then
    at most every :data:`PREVIEW_EVERY_S` (report ``status`` "solving"), so the liquid is seen moving
    toward the solution long before the solve ends; a stale solve stops at its next step.
    A solve that does not lower the objective (the rule ``liquidctl edit`` applies) has no solution.
    """
    if fin.edit.kind == "velocity":
        return solve_velocity(model, prep, fin, stale)
    from liquidctl.edit import empty_target
    from liquidctl.keyframe import edit_keyframe, solve_controls, warp

    params = fin.edit.params
    shown = {"t": None}

    def on_step(iteration, theta, E):
        if stale():
            raise _Superseded
        now = time.perf_counter()
        if on_preview is None or (shown["t"] is not None and now - shown["t"] < PREVIEW_EVERY_S):
            return
        pts = warp(model, params, theta, prep.preview, exact=False,          # V in float32, fewer steps
                   steps=min(params.warp_steps, PREVIEW_WARP_STEPS)).detach().numpy()
        on_preview(pts, {"iterations": iteration, "objective_after": E, "status": "solving"})
        shown["t"] = time.perf_counter()

    try:
        theta, lm = solve_controls(model, prep.frame, fin.controls, params, on_step=on_step)
    except _Superseded:
        return None
    rep = lm.as_dict()
    ok = bool(torch.isfinite(theta).all()) and rep["objective_after"] < rep["objective_before"] * (1 - 1e-6)
    if not ok:
        rep["status"] = f"failed: {empty_target(fin.edit, prep.frame) or 'the solve did not reduce the objective'}"
        return SolveOutcome(fin.obj, None, rep, None, fin.lifted)
    if stale():
        return None
    if on_preview is not None:
        on_preview(warp(model, params, theta, prep.preview).detach().numpy(), dict(rep))
    if stale():
        return None
    solution = {"theta": theta.tolist(), "report": {k: rep[k] for k in SOLUTION_REPORT}}
    # the replay's own path (liquidctl.edit.apply_edit): θ rebuilt from the session's numbers, so the
    # frame shown is bit for bit the keyframe `liquidctl edit` writes (torch's CPU kernels can round
    # differently for another tensor holding the same values)
    replay_theta = torch.tensor(solution["theta"], dtype=torch.float64)
    res = edit_keyframe(model, prep.x, fin.controls, params, theta=replay_theta)
    rep.update({k: v for k, v in res.report.items() if k != "status"})
    if not bool(torch.isfinite(res.x).all()):
        rep["status"] = "failed: the warp left the domain"
        return SolveOutcome(fin.obj, None, rep, None, fin.lifted)
    return SolveOutcome(dict(fin.obj, solution=solution), solution, rep, res.x.detach().numpy(), fin.lifted)


def solve_velocity(model, prep: Prepared, fin: Finalized, stale=lambda: False) -> SolveOutcome | None:
    """A velocity edit's "solve": the divergence-free velocity change of :mod:`liquidctl.velocity_edit` on
    the keyframe (``prep.v`` needed), for its report (the region's particles, the fraction of the target
    reached, the far liquid's change). Nothing is stored from it: accepting recomputes the change from
    the session JSON (``liquidctl edit``), and the positions at K do not change (``x`` is None).
    Raises GuiInputError when the region's core holds no liquid."""
    from liquidctl.velocity_edit import velocity_edit

    if prep.v is None:
        raise GuiInputError("velocity edit: the keyframe's velocities were not read")
    if stale():
        return None
    try:
        res = velocity_edit(model, prep.x, prep.v, torch.as_tensor(fin.lifted, dtype=torch.float64),
                            fin.edit.velocity, fin.edit.params.radius)
    except ValueError as err:
        raise GuiInputError(f"region: {err}") from None
    rep = dict(res.report, region_points=int(len(fin.lifted)), arrow=fin.arrow.tolist(),
               status=res.report.get("status", "converged"))
    if stale():
        return None
    return SolveOutcome(fin.obj, {"report": rep}, rep, None, fin.lifted)


# ----------------------------------------------------------------------------- accepting
def progress_total(edit, n_frames: int, mode: str) -> int:
    """How many progress calls ``edit_sequence`` makes for one edit in ``mode`` (in ``full`` mode its
    planned frames and the edit itself; a restore window that does not splice back re-simulates more,
    and the bar stays full)."""
    from liquidctl.edit import planned_frames
    from liquidctl.session import Session

    if mode != "full":
        return 1
    return planned_frames(Session([edit]), n_frames, mode) + 1


def apply_edits(seq_path, edits, out: Path, mode: str = "full", progress=None, cancelled=None,
                require_complete: bool = True, until: int | None = None):
    """``liquidctl edit`` of ``edits`` (parsed :class:`liquidctl.session.Edit`) into a new sequence ``out``.

    ``progress(done, total)`` after each frame; ``cancelled()`` → stop (the
    partial output is removed by edit_sequence). Returns (edit JSONs with
    their solutions, report). Without ``require_complete`` the input may be
    a sequence whose simulation was stopped part way: the output then has
    its frames written (0 … frames_written − 1, re-simulated after the edit
    as ``liquidctl edit`` does) and the same frame count to reach, and is
    incomplete too — :func:`simulate_scene` with ``resume`` goes on from its
    last frame. ``until``: the frames written stop there (``liquidctl.edit.edit_sequence``).
    """
    from liquidctl.edit import edit_sequence
    from liquidctl.session import Session

    seq = Sequence.open(seq_path, require_complete=require_complete)
    n = seq.frames_written if until is None else min(seq.frames_written, until)
    total = sum(progress_total(e, n, mode) for e in edits)
    done = [0]

    def cb(stage, info):
        if cancelled is not None and cancelled():
            raise Cancelled()
        done[0] += 1
        if progress is not None:
            progress(min(done[0], total), total, stage)

    session = Session(list(edits), "gui")
    report = edit_sequence(seq, session, Path(out), mode=mode, progress=cb, until=until)
    return [e.to_json() for e in session.edits], report


def accept_plan(root: str, shown: str, history: list, obj: dict, mode: str = "full",
                reuse: bool = True, sequences=None) -> tuple[str, list]:
    """Where accepting ``obj`` applies it: (sequence, the accepted edits it re-applies with it).

    ``history``: the accepted edits' session JSON in the order they were made; ``shown``: the sequence
    they produced; ``sequences`` (optional): the sequence each accept produced, ``sequences[j]`` that
    of ``history[:j + 1]`` (the last is ``shown``). An edit on or after every accepted edit's frame
    goes on ``shown`` alone (the frame order the paper asks for). One before an accepted edit's frame
    gives the frames of ``liquidctl edit ROOT session.json`` for the session the editor saves
    (history order, ``obj`` last; edits are applied in frame order, an accepted edit whose keyframe
    the new one re-simulates is solved again there, one that a restore splices back before is
    replayed on the frames it was made on). Where that can be had with less work, ``obj`` and the
    accepted edits after its frame go on ``shown`` (:func:`reuses_shown`), or ``obj`` and the accepted
    edits made after the first few go on those first few's sequence (:func:`reusable_base`);
    otherwise the whole session goes again on ``root``. (``reuse`` False: ``shown`` may still be
    growing, a background simulation writes it.)
    """
    if all(h["frame"] <= obj["frame"] for h in history):
        return shown, []
    later = [h for h in history if h["frame"] > obj["frame"]]
    if reuse and reuses_shown(root, shown, history, obj, mode):
        return shown, later
    plan = reusable_base(root, history, sequences, obj, mode) if reuse and sequences else None
    return plan if plan is not None else (root, list(history))


def _effective_params(obj: dict):
    """An edit JSON's parameters as the accept applies them (a stored solution's own, else the edit's)."""
    from liquidctl.keyframe import EditParams

    raw = (obj.get("solution") or {}).get("params") or obj.get("params") or {}
    return EditParams.from_dict({**EditParams().as_dict(), **raw})


def first_changed_frame(obj: dict) -> int:
    """The first frame an edit writes: its keyframe for a velocity edit, else the frame after its
    blend window's start (liquidctl.edit: ``changed_frames``)."""
    from liquidctl.propagate import window_start

    if obj.get("kind") == "velocity":
        return int(obj["frame"])
    return window_start(int(obj["frame"]), _effective_params(obj)) + 1


def reuses_shown(root: str, shown: str, history: list, obj: dict, mode: str = "full") -> bool:
    """Whether an edit before an accepted edit's frame may go on ``shown`` with only the accepted edits
    after its frame K re-applied, writing the frames the whole session on ``root`` gives, bit for bit.

    The run on the root applies the edits at or before K first (their frames are ``shown``'s up to the
    first frame a later edit writes), then ``obj``, which re-simulates every frame after K when it does
    not restore; each later edit is then solved again on those frames (``obj`` re-simulated its keyframe
    and was made after it) and reads only frames ``obj`` wrote. So it holds in the full mode when:
    ``obj`` does not restore; every later edit writes only frames after K (its blend window starts at
    or after K); no earlier edit restores (its re-simulated frames reaching K would make the root's run
    solve ``obj`` again); every accept from ``root`` to ``shown`` was made in the full mode (an
    earlier edit accepted in another mode did not re-simulate what the root's run re-simulates);
    and ``shown`` has as many frames as ``root``."""
    K = int(obj["frame"])
    if mode != "full" or _effective_params(obj).restore > 0:
        return False
    if any(_effective_params(h).restore > 0 for h in history if h["frame"] < K):
        return False
    if any(first_changed_frame(h) <= K for h in history if h["frame"] > K):
        return False
    return frames_written(shown) == frames_written(root) and _accepted_in_full_mode(root, shown)


def reusable_base(root: str, history: list, sequences: list, obj: dict, mode: str = "full") -> tuple[str, list] | None:
    """Where an edit before an accepted edit's frame K may go with fewer edits re-applied than on the root,
    writing the frames the whole session on ``root`` gives, bit for bit: (sequence, the accepted edits
    re-applied, in history order), or None.

    The sequence is ``sequences[m - 1]``, that of the first m accepted edits, for the largest m for
    which the run on the root applies exactly those first: they are all at or before K, and none of
    the later accepted edits at or before K lies before the last of their frames. That run's frames
    are then that sequence's when it goes on to the rest (the later accepted edits and ``obj``, in
    frame order), which reads only frames it writes or those of the first m: so ``obj`` may restore
    and a later edit's blend window may reach back before K. It holds in the full mode when none of
    the first m restores (a restore of theirs reaching a later keyframe makes the root's run solve
    that edit again, which a run without them cannot know), every accept from ``root`` to that
    sequence was made in the full mode and it has as many frames as ``root``."""
    K = int(obj["frame"])
    if mode != "full" or len(sequences) != len(history):
        return None
    # the first m can only be among the leading edits at or before K that do not restore
    lead = 0
    while lead < len(history) and history[lead]["frame"] <= K and _effective_params(history[lead]).restore == 0:
        lead += 1
    for m in range(lead, 0, -1):
        rest = history[m:]
        last = max(h["frame"] for h in history[:m])
        if any(h["frame"] < last for h in rest):      # the root's run would apply it among the first m
            continue
        base = str(sequences[m - 1])
        if frames_written(base) == frames_written(root) and _accepted_in_full_mode(root, base):
            return base, list(rest)
    return None


def _accepted_in_full_mode(root: str, shown: str) -> bool:
    """Whether each edited sequence from ``shown`` back to ``root`` (its manifest's ``parent``) was made in
    the full mode (its ``edit_mode``)."""
    root_p, cur = Path(root).resolve(), Path(shown).resolve()
    seen = set()
    while cur != root_p:
        try:
            m = Sequence.open(cur).manifest
        except (SequenceError, OSError):                 # a link of the chain is gone: no reuse
            return False
        if m.get("edit_mode") != "full" or not m.get("parent") or cur in seen:
            return False
        seen.add(cur)
        cur = Path(m["parent"]).resolve()
    return True


def accepted_edits(seq_path, obj: dict, n_frames: int, history=()) -> list:
    """The parsed edits an accept applies (``history`` then ``obj``), checked against ``seq_path``'s
    scene and ``n_frames``. Raises GuiInputError naming the accepted edit at fault."""
    model = project(seq_path).model
    edits = []
    for h in history:
        try:
            edits.append(check_edit(h, model, n_frames))
        except GuiInputError as err:
            raise GuiInputError(f"the accepted edit on frame {h.get('frame')}: {err}") from None
    return [*edits, check_edit(obj, model, n_frames)]


def accept_until(obj: dict, history: list, mode: str, resumed: bool) -> int | None:
    """K + 1 when the frames after the edit's keyframe K are left to the background simulation
    (``resumed``: a scene's simulation is wanted, so it resumes the edited sequence from its last
    frame — the frames ``liquidctl edit`` would re-simulate after K, bit for bit): the full mode,
    no restore (a restore window reads the input's frames after K and may hand them back) and no
    accepted edit re-applied with it. None otherwise: the accept writes every frame itself."""
    if not resumed or mode != "full" or history or (obj.get("params") or {}).get("restore", 0):
        return None
    return int(obj["frame"]) + 1


def accept(seq_path, obj: dict, n_frames: int | None, out: Path, mode: str = "full", progress=None,
           cancelled=None, history=(), until: int | None = None):
    """Accept an edit (session JSON with its solution) on the sequence ``seq_path``: (edit JSON, report).

    ``history``: accepted edits (session JSON) re-applied with it, from :func:`accept_plan`; the report
    then lists them under ``reapplied`` (frame, solved again on new frames or not). The sequence may be
    incomplete (a simulation stopped for this accept; see :func:`apply_edits`); ``n_frames`` None: the
    frames it has written now. ``until``: write frames below it only (:func:`accept_until`), leaving
    the rest to a resumed simulation."""
    if n_frames is None:
        n_frames = frames_written(seq_path)
    edits = accepted_edits(seq_path, obj, n_frames, history)
    objs, report = apply_edits(seq_path, edits, out, mode, progress, cancelled, require_complete=False,
                               until=until)
    last = len(edits) - 1
    rep = next(r for r in report["edits"] if r["edit"] == last)
    if history:
        rep = dict(rep, reapplied=[{"frame": r["frame"], "resolved_on_new_frames": bool(r.get("resolved_on_new_frames"))}
                                   for r in report["edits"] if r["edit"] != last])
    return objs[last], rep


def replay_session(root, edits: list, work_dir, progress=None, cancelled=None):
    """Accept a session's edits (parsed, in the file's order) one after another as the window does, one new
    sequence each in ``work_dir`` (so each can be undone): yields (edit JSON, its sequence, its report).
    The first failure raises (``progress(i, done, total, stage)``; ``cancelled()`` → Cancelled)."""
    cur, made, made_seqs = str(root), [], []
    for i, e in enumerate(edits):
        obj = e.to_json()
        seq, history = accept_plan(str(root), cur, made, obj, "full", sequences=made_seqs)
        out = new_out(work_dir, "edit")
        cb = None if progress is None else (lambda done, total, stage, i=i: progress(i, done, total, stage))
        new_obj, rep = accept(seq, obj, None, out, "full", cb, cancelled, history)
        yield new_obj, out, rep
        cur = str(out)
        made.append(new_obj)
        made_seqs.append(cur)


def frames_written(seq_path) -> int:
    """How many frames the sequence has on disk now (its manifest read again)."""
    return Sequence.open(seq_path).frames_written


# ----------------------------------------------------------------------------- sessions
def session_object(edits: list) -> dict:
    return {"version": 1, "edits": list(edits)}


def save_session(path, edits: list, model=None, n_frames: int | None = None) -> Path:
    """Write the session JSON atomically (sim.sequence's writer), checked against the sequence's
    ``model`` and ``n_frames`` when given; refuses an empty session."""
    from liquidctl.session import SessionError, parse_session

    if not edits:
        raise GuiInputError("nothing to save: no solved or accepted edit")
    from sim.sequence import atomic_write_json

    try:
        parse_session(session_object(edits), str(path), model, n_frames)      # never write a session liquidctl refuses
    except SessionError as err:
        raise GuiInputError(str(err)) from None
    path = Path(path)
    atomic_write_json(path, session_object(edits))
    return path


def read_session(path, seq_path) -> list:
    """A session file checked against a sequence: its parsed edits. Raises GuiInputError."""
    from liquidctl.session import SessionError, load_session

    p = project(seq_path)
    try:
        return load_session(path, p.model, p.seq.frames_written).edits
    except SessionError as err:
        raise GuiInputError(str(err)) from None


# ----------------------------------------------------------------------------- simulating
def simulate_scene(scene: Scene, out: Path, progress=None, cancelled=None, resume: bool = False) -> Sequence:
    """liquidctl.simulate of a scene into ``out``; ``progress(frames_written, total)`` per frame.

    ``cancelled()`` is asked after each frame is on disk and its manifest written, so a stop leaves a
    valid incomplete sequence (sim.sequence's contract) that ``resume`` continues from its last frame
    (an edited sequence too: ``liquidctl edit`` keeps its parent's scene in the manifest)."""
    from liquidctl.simulate import simulate

    def cb(i, stats):
        if progress is not None:
            progress(i + 1, scene.frames)
        if cancelled is not None and cancelled():
            raise Cancelled()

    return simulate(scene, Path(out), resume=resume, progress=cb)


def describe_error(err: BaseException) -> str:
    """One line for the status line from a liquidctl error."""
    if isinstance(err, (SequenceError, SceneError, GuiInputError)):
        return str(err)
    from liquidctl.session import SessionError

    if isinstance(err, SessionError):
        return str(err)
    return f"{type(err).__name__}: {err}"
