"""The editor's state, apart from any window (no Open3D here).

:class:`EditorState` is what the tools change; :meth:`gui.display.Display.apply_state`
pushes it into the widgets and the 3D scene. The functions below are the
editor's actions on that state: each mutates it in place, sets ``status``,
and returns whether it did something, so tests drive them without a window.

Undo model (Ctrl+Z / Ctrl+Shift+Z): an edit in progress (drawn, maybe solved,
not accepted) is undone first — it is put aside and the frame shows the
unedited liquid again; then accepted edits are undone one at a time. Accepted
edits each produced a sequence on disk, so undoing one only switches the
displayed sequence back to its predecessor and redoing it switches forward
again: nothing is recomputed. Starting a new edit clears the redo stack.

Simulating in the background (issue 13 §2): a scene opened in the editor is
simulated on its own worker while the user plays, scrubs and edits the
frames already written (``simulating`` names the sequence being written,
``busy`` stays None). Accepting an edit on frame K stops that simulation at
the end of its current frame (the sequence on disk stays valid and
resumable), writes the edit's frames up to K (``busy`` = "accept", the only
modal state; the frames after K are ``stale`` on the timeline until it
ends), and then the simulation resumes on the edited sequence from K to the
scene's frame count (gui.actions.accept_until; an edit with restore, or one
that re-applies accepted edits, re-simulates its frames in the accept). The
rule behind it (:func:`simulation_wanted`): while ``simulate_wanted``, the sequence shown is simulated to its end whenever it
is incomplete and no accept or replay runs; undo and redo therefore move the
simulation to the sequence they show. Cancel (Esc) stops the accept in
progress if there is one (the simulation then resumes where it was), else the
simulation (and no longer wants it).
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np

from liquidctl.keyframe import EditParams

#: tool name → key. The stroke tools are named after the particle subset they target.
TOOLS = {"camera": "C", "free_surface": "S", "boundary": "B", "medial": "M", "drag": "D", "velocity": "V",
         "patch": "P"}
STROKE_TOOLS = ("free_surface", "boundary", "medial")
ARROW_TOOLS = ("drag", "velocity")          # drawn as an arrow: the press point and where the mouse is now
TOOL_LABELS = {"camera": "Camera", "free_surface": "Surface stroke", "boundary": "Boundary stroke",
               "medial": "Medial stroke", "drag": "Drag", "velocity": "Velocity arrow", "patch": "Mesh patch"}

#: A velocity arrow's gain, 1/s: an arrow of L metres (2D: in the world; 3D: in the plane facing the camera
#: through the liquid under the press point) asks for L · ARROW_GAIN m/s, i.e. the arrow is where the liquid
#: there would go in 1 / ARROW_GAIN = 0.2 s at the target velocity.
ARROW_GAIN = 5.0

#: the params a velocity edit takes (liquidctl.session.VELOCITY_PARAMS; the rest belong to the keyframe solve)
VELOCITY_PARAMS = ("radius", "restore", "restore_tol", "open_cells")
#: params used only when an edit is accepted: changing one re-writes the edit's session JSON, not its solve
ACCEPT_ONLY = ("restore", "restore_tol")

_DEFAULTS = EditParams()


@dataclass(frozen=True)
class ParamSpec:
    name: str
    label: str
    integer: bool
    lo: float
    hi: float
    tip: str

    @property
    def default(self):
        return getattr(_DEFAULTS, self.name)


#: the parameters the side panel exposes (the session's ``params``; docs/formats.md)
PARAMS = (
    ParamSpec("f0", "f0 locality", False, 0.05, 3.0, "smallest fade rate of a basis, per cell (Fig. 7)"),
    ParamSpec("width", "W patch width", False, 0.5, 16.0, "3D stroke patch width, cells"),
    ParamSpec("depth_alpha", "depth alpha", False, 0.05, 8.0, "3D depth fall-off of the patch (Fig. 15)"),
    ParamSpec("w_r", "w_r", False, 0.0, 0.5, "weight of E_reg, eq. 8: larger stays closer to the original"),
    ParamSpec("w_l", "w_l", False, 0.0, 2.0, "weight of E_lap, eq. 9: larger is smoother"),
    ParamSpec("n_a", "N_A steps", True, 1, 40, "forward-Euler steps of D^-1"),
    ParamSpec("n_bases", "bases", True, 1, 40, "cap on the number of force bases"),
    ParamSpec("window", "window w", True, 1, 200, "frames before the keyframe that the edit is blended into"),
    ParamSpec("ramp_slope", "ramp F'(1)", False, 0.0, 3.0, "end slope of the blend ramp F (Fig. 10)"),
    ParamSpec("restore", "restore r", True, 0, 200, "frames after the keyframe pulled back to the parent "
              "when accepted (0: none; issue 13)"),
    ParamSpec("restore_tol", "restore tol", False, 0.1, 4.0, "cells: how close the restored surface must come "
              "to the parent's before the parent's frames take over"),
    ParamSpec("radius", "V radius", False, 0.5, 16.0, "velocity arrow (V): cells around the press point the "
              "target velocity reaches"),
    ParamSpec("open_cells", "open_cells", False, 0.0, 16.0, "radius (cells) of the opening of §4: liquid "
              "thinner than about twice it is not the main body strokes and drags land on (0: none); lower it "
              "to edit thin sheets and splashes"),
    ParamSpec("design_resolution", "design grid", True, 0, 512, "cells along the longest axis of the coarser "
              "grid strokes, drags and patches are designed on (0: the sequence's; the paper: a quarter of it)"),
)
PARAM_NAMES = tuple(p.name for p in PARAMS)
_SPEC = {p.name: p for p in PARAMS}
_EDIT_PARAM_FIELDS = {f.name for f in fields(EditParams)}

_ids = itertools.count(1)


def default_params() -> dict:
    return {p.name: p.default for p in PARAMS}


def rotation_from_euler(degrees) -> np.ndarray:
    """R = Rz · Ry · Rx (3, 3) of angles (rx, ry, rz) in degrees about the world axes."""
    ax, ay, az = np.radians(np.asarray(degrees, dtype=np.float64))
    cx, sx, cy, sy, cz, sz = np.cos(ax), np.sin(ax), np.cos(ay), np.sin(ay), np.cos(az), np.sin(az)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def euler_from_rotation(R) -> np.ndarray:
    """(rx, ry, rz) degrees with R = Rz · Ry · Rx (ry in [−90, 90])."""
    R = np.asarray(R, dtype=np.float64)
    ry = np.arcsin(np.clip(-R[2, 0], -1.0, 1.0))
    if abs(R[2, 0]) < 1 - 1e-9:
        rx, rz = np.arctan2(R[2, 1], R[2, 2]), np.arctan2(R[1, 0], R[0, 0])
    else:                                            # gimbal lock: put it all in rz
        rx, rz = 0.0, np.arctan2(-R[0, 1], R[1, 1])
    return np.degrees([rx, ry, rz])


def axis_rotation(axis, degrees: float) -> np.ndarray:
    """Rotation (3, 3) by ``degrees`` about the unit ``axis`` (Rodrigues)."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / max(np.linalg.norm(a), 1e-300)
    t = np.radians(degrees)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(t) * K + (1 - np.cos(t)) * K @ K


#: the patch fields of the side panel: position (m), rotation about x, y, z (degrees), uniform scale
PATCH_FIELDS = ("x", "y", "z", "rx", "ry", "rz", "scale")


@dataclass
class Placement:
    """Where a mesh patch sits: a file vertex v goes to position + scale · R (v − centre), metres.

    ``vertices`` (V, 3) and ``faces`` (F, 3) are the mesh as read (file coordinates), kept for
    drawing; ``centre`` is the middle of their bounding box. The session stores the same
    placement as its 4×4 ``transform`` (world = T @ [v, 1]).
    """

    mesh: str
    vertices: np.ndarray
    faces: np.ndarray
    position: np.ndarray
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    scale: float = 1.0

    @property
    def centre(self) -> np.ndarray:
        return 0.5 * (self.vertices.min(0) + self.vertices.max(0))

    def transform(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.scale * self.rotation
        T[:3, 3] = self.position - T[:3, :3] @ self.centre
        return T

    def world(self) -> np.ndarray:
        """The mesh's vertices placed: (V, 3) metres."""
        T = self.transform()
        return self.vertices @ T[:3, :3].T + T[:3, 3]

    def fields(self) -> dict:
        rx, ry, rz = euler_from_rotation(self.rotation)
        x, y, z = self.position
        return dict(x=x, y=y, z=z, rx=rx, ry=ry, rz=rz, scale=self.scale)


def fit_scale(vertices, size, dx: float) -> float:
    """A first scale for a patch: 1 when the mesh already has a sensible size in the scene's metres
    (a bounding-box diagonal of 2 cells up to half the domain's smallest side), else the scale that
    makes that diagonal a quarter of the smallest side."""
    diag = float(np.linalg.norm(np.ptp(np.asarray(vertices, dtype=np.float64), axis=0)))
    side = float(min(size))
    if 2 * dx <= diag <= 0.5 * side:
        return 1.0
    return 0.25 * side / max(diag, 1e-12)


@dataclass
class PendingEdit:
    """The edit in progress: drawn on frame ``frame``, maybe solved, not yet accepted.

    ``pixels`` are scene-view pixels (u right, v down, from the view's top-left
    corner) as drawn, ``points`` the same positions in world metres (2D: on the
    z = 0 plane, (x, y); 3D: on the plane through the domain centre facing the
    camera, for drawing — the solve lifts 3D strokes with liquidctl.lift).
    ``camera`` is the view they were drawn in (liquidctl.camera.Camera fields).

    A velocity edit (tool V) is drawn like a drag, as an arrow: its region is
    the press point, its target velocity the arrow times :data:`ARROW_GAIN`.
    Shift+drag with V brushes a region first (``region_pixels`` and
    ``region_points``, under ``region_camera``; ``brushing`` while drawn): the
    arrow drawn next on that frame takes it as its region instead.
    It has no keyframe solve: "solving" it checks the region and computes the
    divergence-free velocity change (``solution`` then holds that change's
    report, and ``session_edit`` has no ``solution`` — the session stores
    none for this kind); its positions at K do not change, so ``result`` stays None.
    """

    kind: str                           # "stroke" | "drag" | "velocity" | "patch"
    target: str | None                  # stroke / patch subset, None for a drag or a velocity arrow
    frame: int
    camera: dict | None
    pixels: list = field(default_factory=list)
    points: list = field(default_factory=list)
    params: dict = field(default_factory=default_params)
    drawing: bool = True
    id: int = field(default_factory=lambda: next(_ids))
    revision: int = 0                   # bumped whenever the inputs of the solve change
    solving: bool = False
    solved_revision: int = -1           # revision the solution/result belong to
    solution: dict | None = None        # {"theta", "report"} as the session stores it (velocity: {"report"})
    report: dict | None = None          # the full solve + warp report
    result: object = None               # display data of the warped frame (see gui.actions.FrameView)
    lifted: object = None               # control points the solve used, (P, d) world metres (for drawing)
    session_edit: dict | None = None    # the edit as the session stores it, solution included
    patch: Placement | None = None      # a patch edit's mesh and where it sits
    region_pixels: list = field(default_factory=list)   # a velocity edit's brushed region (empty: the press point)
    region_points: list = field(default_factory=list)
    region_camera: dict | None = None
    brushing: bool = False              # the region is being brushed (Shift+drag with V)

    @property
    def has_arrow(self) -> bool:
        """Whether the edit has what it needs to be solved (a brushed region alone has no arrow yet)."""
        return self.kind != "velocity" or len([p for p in self.pixels if p is not None]) >= 2

    @property
    def solved(self) -> bool:
        return self.solution is not None and self.solved_revision == self.revision


@dataclass
class AcceptedEdit:
    """An accepted edit: its session JSON (solution included) and the sequence it produced."""

    edit: dict
    sequence: str
    report: dict = field(default_factory=dict)


@dataclass
class EditorState:
    root: str | None = None             # the sequence the session's edits apply to
    dim: int = 0
    size: tuple = ()
    n_frames: int = 0                   # frames available (grows while a scene simulates)
    fps: float = 30.0
    complete: bool = False
    frame: int = 0
    playing: bool = False
    tool: str = "camera"
    params: dict = field(default_factory=default_params)
    edit: PendingEdit | None = None
    accepted: list = field(default_factory=list)      # [AcceptedEdit]
    redo: list = field(default_factory=list)          # [("pending", PendingEdit) | ("accepted", AcceptedEdit)]
    preview: np.ndarray | None = None   # warped downsampled particles (M, d) m of the edit in progress
    ghost: bool = False
    show_particles: bool = True
    show_surface: bool = True
    auto_solve: bool = True
    accept_mode: str = "full"
    busy: str | None = None             # "accept" | "replay" while a modal long job runs
    simulating: str | None = None       # the sequence the background simulation is writing (not modal)
    simulate_wanted: bool = False       # a scene was opened: incomplete sequences shown are simulated on
    stale_from: int | None = None       # frames from here on of the sequence shown are being re-simulated
    sim_text: str = ""                  # the background simulation's progress line
    sim_progress: float = 0.0           # its fraction of the scene's frames
    progress: float = 0.0
    progress_text: str = ""
    status: str = "Open a sequence (Ctrl+O)"
    session_path: str | None = None
    work_dir: str | None = None
    messages: list = field(default_factory=list)      # status history (the log)

    @property
    def sequence(self) -> str | None:
        """The sequence shown: the result of the last accepted edit, or the root."""
        return self.accepted[-1].sequence if self.accepted else self.root

    @property
    def parent_sequence(self) -> str | None:
        """What the ghost shows: the sequence before the last accepted edit (None if none)."""
        if len(self.accepted) >= 2:
            return self.accepted[-2].sequence
        return self.root if self.accepted else None

    @property
    def loaded(self) -> bool:
        return self.root is not None and self.n_frames > 0


# ----------------------------------------------------------------------------- status
_PLAIN = str.maketrans({"→": "->", "…": "...", "—": "-", "α": "alpha", "←": "<-"})


def plain(text: str) -> str:
    """Text the GUI font can draw (its glyphs stop at Latin-1)."""
    return text.translate(_PLAIN)


def say(state: EditorState, message: str) -> None:
    message = plain(message)
    state.status = message
    state.messages.append(message)
    del state.messages[:-200]


def refuse(state: EditorState, message: str) -> bool:
    """Report bad input; the state is otherwise left as it was."""
    say(state, message)
    return False


# ----------------------------------------------------------------------------- loading
def load_sequence(state: EditorState, path: str, dim: int, size, n_frames: int, fps: float,
                  complete: bool) -> None:
    """Show a new root sequence (discarding edits of a previous one)."""
    state.root, state.dim, state.size = str(path), int(dim), tuple(float(s) for s in size)
    state.n_frames, state.fps, state.complete = int(n_frames), float(fps), bool(complete)
    state.frame = min(state.frame, max(0, state.n_frames - 1))
    state.edit, state.preview, state.playing = None, None, False
    state.accepted, state.redo = [], []
    state.show_particles = state.dim == 2          # in 3D the surface hides them and they cost drawing time


def frames_grew(state: EditorState, n_frames: int, complete: bool) -> None:
    state.n_frames, state.complete = int(n_frames), bool(complete)


def shown_counts(state: EditorState, n_frames: int, complete: bool) -> None:
    """The sequence shown changed (accept, undo, redo): its frame count; the current frame stays
    where it is when that frame exists there, else goes to the last frame."""
    frames_grew(state, n_frames, complete)
    state.frame = min(state.frame, max(0, state.n_frames - 1))


# ----------------------------------------------------------------------------- background simulation
def simulation_wanted(state: EditorState) -> str | None:
    """The sequence the background simulation should be writing now, or None: the one shown, while a
    scene's simulation is wanted, that sequence is incomplete and no accept or replay runs."""
    if not state.simulate_wanted or state.busy or not state.loaded or state.complete:
        return None
    return state.sequence


def simulation_started(state: EditorState, path: str, total: int, resume_from: int = 0) -> None:
    """The background simulation of ``path`` began (from frame ``resume_from``). The status line keeps
    what the last action said (an accept's result, a cancel); the progress bar's label says this."""
    state.simulating = str(path)
    state.sim_text = f"Simulating {Path(path).name}: {resume_from}/{total} frames"
    state.sim_progress = resume_from / max(total, 1)


def simulation_progress(state: EditorState, path: str, done: int, total: int) -> bool:
    """Frames 0..done-1 of ``path`` are on disk; counted when ``path`` is the sequence shown."""
    if str(path) != state.sequence:
        return False
    frames_grew(state, done, done >= total)
    if state.simulating == str(path):
        state.sim_text = f"Simulating {Path(path).name}: {done}/{total} frames"
        state.sim_progress = done / max(total, 1)
    return True


def simulation_stopped(state: EditorState, path: str, why: str, message: str = "") -> None:
    """The background simulation of ``path`` ended: ``why`` is "done", "stopped" (cancelled, or moved to
    another sequence; the frames so far stay valid and resumable) or "failed" (then no longer wanted)."""
    if state.simulating == str(path):
        state.simulating, state.sim_text = None, ""
    if why == "failed":
        state.simulate_wanted = False
    if message:
        say(state, message)


def cancel_target(state: EditorState) -> str | None:
    """What Cancel (Esc) stops: the accept or replay in progress (just that), else the background
    simulation (which is then no longer wanted), else nothing (None)."""
    if state.busy:
        return state.busy
    if state.simulating:
        state.simulate_wanted = False
        return "simulate"
    return None


def is_stale(state: EditorState, frame: int) -> bool:
    """Whether frame ``frame`` of the sequence shown is about to be replaced (the accept in progress
    re-simulates it)."""
    return state.stale_from is not None and frame >= state.stale_from


# ----------------------------------------------------------------------------- timeline
def set_frame(state: EditorState, i: int) -> bool:
    if not state.loaded:
        return refuse(state, "No sequence loaded: open one with Ctrl+O")
    i = int(min(max(i, 0), state.n_frames - 1))
    if i == state.frame:
        return False
    state.frame = i
    return True


def step(state: EditorState, delta: int, wrap: bool = False) -> bool:
    if not state.loaded:
        return refuse(state, "No sequence loaded: open one with Ctrl+O")
    i = state.frame + delta
    if wrap:
        i %= state.n_frames
    return set_frame(state, i)


def toggle_play(state: EditorState) -> bool:
    if not state.loaded:
        return refuse(state, "No sequence loaded: open one with Ctrl+O")
    if state.n_frames < 2:
        return refuse(state, "Nothing to play: the sequence has one frame")
    state.playing = not state.playing
    return True


# ----------------------------------------------------------------------------- tools
def set_tool(state: EditorState, tool: str) -> bool:
    if tool not in TOOLS:
        return refuse(state, f"Unknown tool {tool!r}")
    if tool == "patch" and state.loaded and state.dim != 3:
        return refuse(state, "Mesh patches are for 3D scenes")
    state.tool = tool
    if tool != "camera" and not state.loaded:
        say(state, f"{TOOL_LABELS[tool]}: no frame loaded yet")
    elif tool == "patch":
        say(state, "Mesh patch (P): drag moves it, Shift+drag rotates, Ctrl+drag scales")
    else:
        say(state, f"{TOOL_LABELS[tool]} ({TOOLS[tool]})" + ("" if tool == "camera" else ": drag in the view to draw"))
    return True


def begin_edit(state: EditorState, pixel, point, camera: dict | None) -> bool:
    """Mouse down with a drawing tool: start a new edit at the current frame."""
    if state.tool not in STROKE_TOOLS and state.tool not in ARROW_TOOLS:
        return False
    if not _may_begin(state, TOOL_LABELS[state.tool]):
        return False
    kind = state.tool if state.tool in ARROW_TOOLS else "stroke"
    e = PendingEdit(kind, None if kind != "stroke" else state.tool, state.frame, camera,
                    params=dict(state.params))
    e.pixels.append([float(pixel[0]), float(pixel[1])])
    e.points.append([float(c) for c in point])
    old = state.edit
    if kind == "velocity" and old is not None and old.kind == "velocity" and old.frame == e.frame \
            and old.region_points and not old.drawing:
        # the arrow of a brushed region (a new arrow on it keeps it too)
        e.region_pixels, e.region_points = list(old.region_pixels), list(old.region_points)
        e.region_camera = old.region_camera
    _replace_edit(state, e)
    return True


def begin_region(state: EditorState, pixel, point, camera: dict | None) -> bool:
    """Shift+press with the velocity tool: start brushing a velocity edit's region on the current frame
    (a new edit, without an arrow until one is drawn)."""
    if state.tool != "velocity" or not _may_begin(state, "Velocity region"):
        return False
    e = PendingEdit("velocity", None, state.frame, None, params=dict(state.params), brushing=True,
                    region_camera=camera)
    e.region_pixels.append([float(pixel[0]), float(pixel[1])])
    e.region_points.append([float(c) for c in point])
    _replace_edit(state, e)
    return True


def _may_begin(state: EditorState, label: str) -> bool:
    """Whether a new edit may start now (a frame loaded, no job in the way); pauses playback if so."""
    if not state.loaded:
        return refuse(state, f"{label}: no frame loaded")
    if state.busy:
        return refuse(state, f"Busy ({state.busy}): wait or cancel before editing")
    state.playing = False
    return True


def _replace_edit(state: EditorState, e: PendingEdit) -> None:
    if state.edit is not None:           # the edit it replaces can come back with redo
        state.redo = [("pending", state.edit)]
    else:
        state.redo = []
    state.edit, state.preview = e, None


def begin_patch(state: EditorState, placement: Placement, camera: dict | None) -> bool:
    """A mesh patch read from a file becomes the edit in progress on the current frame (3D only)."""
    if not state.loaded:
        return refuse(state, "Mesh patch: no frame loaded")
    if state.dim != 3:
        return refuse(state, "Mesh patches are for 3D scenes")
    if state.busy:
        return refuse(state, f"Busy ({state.busy}): wait or cancel before editing")
    state.playing = False
    e = PendingEdit("patch", "free_surface", state.frame, camera, params=dict(state.params), drawing=False,
                    patch=placement)
    e.revision = 1
    state.redo = [("pending", state.edit)] if state.edit is not None else []
    state.edit, state.preview = e, None
    say(state, f"Patch {Path(placement.mesh).name} on frame {e.frame}: drag moves it, Shift+drag rotates, "
               "Ctrl+drag scales" + (" - solving" if state.auto_solve else " - Enter solves"))
    return True


def patch_edit(state: EditorState) -> PendingEdit | None:
    """The patch edit in progress on the current frame, if any."""
    e = state.edit
    return e if e is not None and e.kind == "patch" and e.frame == state.frame else None


def place_patch(state: EditorState, position=None, rotation=None, scale=None) -> bool:
    """Move / rotate / scale the patch in progress (new values, not increments); it must be re-solved."""
    e = patch_edit(state)
    if e is None:
        return refuse(state, "No mesh patch on this frame: press P to load one")
    if state.busy:
        return refuse(state, f"Busy ({state.busy}): wait or cancel")
    pl = e.patch
    if position is not None:
        p = np.asarray(position, dtype=np.float64)
        pl.position = np.clip(p, 0.0, np.asarray(state.size, dtype=np.float64))
    if rotation is not None:
        u, _, vt = np.linalg.svd(np.asarray(rotation, dtype=np.float64))     # stay orthonormal
        pl.rotation = u @ vt
    if scale is not None:
        if not (np.isfinite(scale) and scale > 0):
            return refuse(state, f"Patch scale must be positive, got {scale}")
        pl.scale = float(min(max(scale, 1e-3), 1e3))
    e.revision += 1
    return True


def set_patch_field(state: EditorState, name: str, value) -> bool:
    """A panel field of the patch (:data:`PATCH_FIELDS`)."""
    e = patch_edit(state)
    if e is None:
        return refuse(state, "No mesh patch on this frame: press P to load one")
    try:
        v = float(value)
    except (TypeError, ValueError):
        return refuse(state, f"Patch {name}: not a number: {value!r}")
    if not np.isfinite(v) or name not in PATCH_FIELDS:
        return refuse(state, f"Patch {name}: must be a finite number")
    f = e.patch.fields()
    if np.isclose(f[name], v, rtol=1e-7, atol=1e-9):
        return False
    f[name] = v
    if name in ("x", "y", "z"):
        return place_patch(state, position=[f["x"], f["y"], f["z"]])
    if name == "scale":
        return place_patch(state, scale=v)
    return place_patch(state, rotation=rotation_from_euler([f["rx"], f["ry"], f["rz"]]))


def extend_edit(state: EditorState, pixel, point, min_px: float = 2.0) -> bool:
    e = state.edit
    if e is None or not e.drawing:
        return False
    if e.brushing:
        return _append_if_moved(e.region_pixels, e.region_points, pixel, point, min_px)
    if e.kind in ARROW_TOOLS:            # a drag or arrow is its start and where the mouse is now
        if len(e.pixels) == 1:
            e.pixels.append(None)
            e.points.append(None)
        e.pixels[1] = [float(pixel[0]), float(pixel[1])]
        e.points[1] = [float(c) for c in point]
        return True
    return _append_if_moved(e.pixels, e.points, pixel, point, min_px)


def _append_if_moved(pixels: list, points: list, pixel, point, min_px: float) -> bool:
    """Add a sample to a polyline (pixels and their world points) once the mouse moved ``min_px``."""
    last = pixels[-1]
    if np.hypot(pixel[0] - last[0], pixel[1] - last[1]) < min_px:
        return False
    pixels.append([float(pixel[0]), float(pixel[1])])
    points.append([float(c) for c in point])
    return True


def finish_edit(state: EditorState, pixel=None, point=None) -> bool:
    """Mouse up: the edit is complete when it has length; otherwise it is dropped (message)."""
    e = state.edit
    if e is None or not e.drawing:
        return False
    if pixel is not None:
        extend_edit(state, pixel, point, min_px=0.5)
    e.drawing = False
    if e.brushing:                       # a region: solvable once its arrow is drawn
        e.brushing = False
        n = len(e.region_points)
        say(state, f"velocity region on frame {e.frame}: {n} point{'s' if n != 1 else ''} brushed - "
                   "drag the arrow (V) to set its velocity")
        return True
    px = np.asarray([p for p in e.pixels if p is not None], dtype=np.float64)
    length = float(np.linalg.norm(np.diff(px, axis=0), axis=1).sum()) if len(px) > 1 else 0.0
    if length < 2.0:
        name = {"drag": "Drag", "velocity": "Velocity arrow"}.get(e.kind, "Stroke")
        return discard_edit(state, f"{name} too short: press and drag in the view")
    e.revision += 1
    if e.kind == "velocity":
        say(state, f"velocity arrow on frame {e.frame}: {length:.0f} pixels" +
            (" — checking the region" if state.auto_solve else " — Enter checks the region"))
        return True
    what = "drag" if e.kind == "drag" else f"{e.target.replace('_', ' ')} stroke"
    say(state, f"{what} on frame {e.frame}: {len(e.points)} points" +
        (" — solving" if state.auto_solve else " — Enter solves"))
    return True


def discard_edit(state: EditorState, message: str) -> bool:
    """Drop the edit being drawn and bring back the one it replaced (bad input: state untouched)."""
    prev = [e for kind, e in state.redo if kind == "pending"]
    state.edit = prev[0] if prev else None
    state.redo = []
    state.preview = None
    return refuse(state, message)


def set_param(state: EditorState, name: str, value) -> bool:
    """Change a panel parameter; returns True when the edit in progress must be re-solved."""
    spec = _SPEC.get(name)
    if spec is None:
        return refuse(state, f"Unknown parameter {name!r}")
    try:
        v = float(value)
    except (TypeError, ValueError):
        return refuse(state, f"{spec.label}: not a number: {value!r}")
    if not np.isfinite(v):
        return refuse(state, f"{spec.label}: must be finite")
    v = min(max(v, spec.lo), spec.hi)
    v = int(round(v)) if spec.integer else float(f"{v:.4g}")      # sliders hand back float32 values
    if state.params.get(name) == v:
        return False
    state.params[name] = v
    e = state.edit
    if e is not None and not e.drawing:
        e.params[name] = v
        if not param_applies(name, e.kind):
            return False
        if name in ACCEPT_ONLY:           # the solve stays; the session JSON takes the new value
            if e.session_edit is not None:
                e.session_edit = with_params(e.session_edit, e)
            return False
        e.revision += 1
        return True
    return False


def with_params(obj: dict, e: PendingEdit) -> dict:
    """The session JSON ``obj`` of edit ``e`` with its accept-time params (:data:`ACCEPT_ONLY`) taken from
    ``e.params`` now; the others stay as the solve used them."""
    params = {k: v for k, v in obj.get("params", {}).items() if k not in ACCEPT_ONLY}
    params.update({k: v for k, v in param_overrides(e.params, e.frame, e.kind).items() if k in ACCEPT_ONLY})
    out = {k: v for k, v in obj.items() if k != "params"}
    if params:
        out["params"] = params
    return out


def param_applies(name: str, kind: str | None) -> bool:
    """Whether the parameter ``name`` is one an edit of ``kind`` takes (the session refuses the others:
    a velocity edit has no solve, and ``radius`` is the velocity edits' own). ``None``: any edit."""
    if kind is None:
        return True
    return name in VELOCITY_PARAMS if kind == "velocity" else name != "radius"


def param_overrides(params: dict, frame: int, kind: str | None = None) -> dict:
    """The session's ``params`` for an edit of ``kind``: the values that differ from the defaults, of the
    parameters that kind takes (:func:`param_applies`).

    A ``window`` given explicitly may not reach before frame 0 (the session
    parser refuses it), so a changed window is capped at the edit's frame.
    """
    out = {}
    for k, v in params.items():
        if k not in _EDIT_PARAM_FIELDS or v == getattr(_DEFAULTS, k) or not param_applies(k, kind):
            continue
        if k == "window":
            v = min(int(v), frame)
            if v < 1:
                continue
        out[k] = v
    return out


# ----------------------------------------------------------------------------- solving
def can_solve(state: EditorState) -> bool:
    e = state.edit
    if e is None:
        return refuse(state, "Nothing to solve: draw a stroke (S, B, M), a drag (D) or a velocity arrow (V), "
                             "or load a patch (P) first")
    if e.drawing:
        return refuse(state, "Finish the stroke first")
    if not e.has_arrow:
        return refuse(state, "Velocity region brushed: drag the arrow (V) to set its velocity")
    if state.busy:
        return refuse(state, f"Busy ({state.busy}): wait or cancel")
    return True


def solve_started(state: EditorState) -> None:
    if state.edit is not None:
        state.edit.solving = True
        say(state, f"Solving frame {state.edit.frame} …")


def solve_preview(state: EditorState, edit_id: int, revision: int, preview: np.ndarray, report: dict) -> bool:
    """A solve's warped preview particles, while it runs (report status "solving") and at its end.
    Stale results are ignored."""
    e = state.edit
    if e is None or e.id != edit_id or e.revision != revision:
        return False
    state.preview = preview
    if report.get("status") == "solving":
        say(state, f"solving: iteration {report['iterations']}, objective {report['objective_after']:.4g}")
    else:
        say(state, "preview: " + describe_report(report))
    return True


def solve_finished(state: EditorState, edit_id: int, revision: int, solution: dict | None, report: dict,
                   result=None, lifted=None, session_edit: dict | None = None) -> bool:
    e = state.edit
    if e is None or e.id != edit_id:
        return False
    if e.revision != revision:
        return False                     # a newer solve is queued
    e.solving = False
    e.report = report
    if solution is None:
        e.solution, e.result, e.session_edit, state.preview = None, None, None, None
        e.solved_revision = -1
        return refuse(state, f"Solve failed ({report.get('status', '?')}): the frame is left unedited; "
                             "change the stroke or the parameters")
    e.solution, e.result, e.solved_revision, e.lifted = solution, result, revision, lifted
    # a parameter used only on accept (restore) may have changed while it solved
    e.session_edit = None if session_edit is None else with_params(session_edit, e)
    state.preview = None
    say(state, describe_report(report) + " — A accepts")
    return True


def solve_failed(state: EditorState, edit_id: int, revision: int, message: str) -> bool:
    e = state.edit
    if e is not None and e.id == edit_id:
        e.solving = False
        if e.revision == revision:
            e.solution, e.result, state.preview = None, None, None
            e.solved_revision = -1
    return refuse(state, message)


def describe_report(rep: dict) -> str:
    if "achieved_fraction" in rep:        # a velocity edit's change (liquidctl.velocity_edit's report)
        t = ", ".join(f"{c:.2f}" for c in rep.get("target", []))
        return (f"velocity ({t}) m/s over {rep.get('region_particles', 0)} particles: "
                f"{100 * rep['achieved_fraction']:.0f}% reached in {rep.get('rounds', 0)} rounds, "
                f"{rep.get('velocity_ms', 0):.0f} ms")
    parts = [f"{rep.get('iterations', 0)} iterations",
             f"objective {rep.get('objective_before', 0):.4g} → {rep.get('objective_after', 0):.4g}",
             f"solve {rep.get('solve_ms', 0):.0f} ms"]
    if "warp_ms" in rep:
        parts.append(f"warp {rep['warp_ms']:.0f} ms")
    if "volume_change" in rep:
        parts.append(f"volume {100 * rep['volume_change']:+.2f}%")
    return ", ".join(parts)


# ----------------------------------------------------------------------------- accepting
def can_accept(state: EditorState) -> bool:
    e = state.edit
    if state.busy:
        return refuse(state, f"Busy ({state.busy}): wait or cancel")
    if e is None:
        return refuse(state, "Nothing to accept: draw and solve an edit first")
    if e.solving or not e.solved:
        return refuse(state, "Solve the edit first (Enter)" if not e.solving else "Wait for the solve to finish")
    if e.frame >= state.n_frames:
        return refuse(state, f"Frame {e.frame} is not written yet")
    return True


def accept_started(state: EditorState, total: int, reapplied: int = 0) -> None:
    """The accept of the edit in progress began: the frames after its keyframe are stale until it ends
    (in the full mode it re-simulates them; a running simulation is stopped first and resumed after).
    ``reapplied``: accepted edits applied again with it (an edit before one of their frames,
    gui.actions.accept_plan)."""
    state.busy, state.progress = "accept", 0.0
    # only the full mode re-simulates after K (preview blends the window before it, keyframe edits K alone)
    state.stale_from = state.edit.frame + 1 if state.accept_mode == "full" else None
    state.progress_text = f"Accepting: 0/{total} frames"
    again = f", applying the {reapplied} accepted edit(s) again in frame order" if reapplied else ""
    say(state, f"Accepting the edit on frame {state.edit.frame} ({state.accept_mode}{again})…")


def accept_finished(state: EditorState, accepted: AcceptedEdit) -> None:
    state.busy, state.progress, state.progress_text = None, 1.0, ""
    state.stale_from = None
    state.accepted.append(accepted)
    state.edit, state.preview, state.redo = None, None, []
    r = accepted.report
    status = str(r.get("status", ""))
    again = r.get("reapplied", [])
    solved = sorted(a["frame"] for a in again if a["resolved_on_new_frames"])
    say(state, f"Accepted the edit on frame {accepted.edit['frame']}: {accepted.sequence}"
        + (f" ({status})" if status.startswith("failed") else "")
        + (f"; applied the {len(again)} accepted edit(s) again" if again else "")
        + (f", solved again on the new frame(s) {', '.join(map(str, solved))}" if solved else ""))


def busy_ended(state: EditorState, message: str) -> None:
    state.busy, state.progress, state.progress_text = None, 0.0, ""
    state.stale_from = None
    say(state, message)


# ----------------------------------------------------------------------------- undo / redo
def undo(state: EditorState) -> bool:
    if state.busy:
        return refuse(state, f"Busy ({state.busy}): wait or cancel")
    if state.edit is not None:
        e = state.edit
        state.edit, state.preview = None, None
        e.drawing, e.solving = False, False
        state.redo.append(("pending", e))
        say(state, f"Undid the edit in progress on frame {e.frame}")
        return True
    if state.accepted:
        a = state.accepted.pop()
        state.redo.append(("accepted", a))
        say(state, f"Undid the accepted edit on frame {a.edit['frame']}")
        return True
    return refuse(state, "Nothing to undo")


def redo(state: EditorState) -> bool:
    if state.busy:
        return refuse(state, f"Busy ({state.busy}): wait or cancel")
    if not state.redo:
        return refuse(state, "Nothing to redo")
    kind, item = state.redo[-1]
    if kind == "accepted" and state.edit is not None:
        return refuse(state, "Undo the edit in progress before redoing an accepted edit")
    state.redo.pop()
    if kind == "pending":
        state.edit = item
        say(state, f"Redid the edit in progress on frame {item.frame}")
    else:
        state.accepted.append(item)
        say(state, f"Redid the accepted edit on frame {item.edit['frame']}")
    return True


# ----------------------------------------------------------------------------- view toggles
def toggle(state: EditorState, name: str) -> bool:
    if name not in ("ghost", "show_particles", "show_surface", "auto_solve"):
        return refuse(state, f"Unknown toggle {name!r}")
    setattr(state, name, not getattr(state, name))
    if name == "ghost" and state.ghost and state.edit is None and not state.accepted:
        say(state, "Ghost on: nothing edited yet, so there is no parent frame to show")
    return True


# ----------------------------------------------------------------------------- sessions
def session_edits(state: EditorState, include_pending: bool = True) -> list:
    """The session JSON edits in the order they were made (``liquidctl edit`` applies them in frame
    order): the accepted ones, then the edit in progress when it is solved."""
    edits = [a.edit for a in state.accepted]
    e = state.edit
    if include_pending and e is not None and e.solved and e.session_edit is not None:
        edits.append(e.session_edit)
    return edits


def replay_started(state: EditorState, n: int) -> None:
    state.busy, state.progress = "replay", 0.0
    state.progress_text = f"Replaying {n} edit(s)"
    state.accepted, state.redo, state.edit, state.preview = [], [], None, None
    say(state, f"Replaying the session's {n} edit(s)…")


def replay_added(state: EditorState, accepted: AcceptedEdit) -> None:
    state.accepted.append(accepted)
