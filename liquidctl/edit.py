"""Applying an edit session to a sequence (Algorithm 3), writing a new sequence.

Modes: ``keyframe`` (edit the keyframes only), ``preview`` (plus the blended
window of §5.1) and ``full`` (the window re-simulated under ghost forces,
§5.2, then the simulation resumed to the end). The output is assembled in a
hidden ``.NAME.partial-PID`` directory next to ``out`` and renamed into
place only when complete, so an interrupted edit never leaves a sequence
that looks finished; the input is never modified.
"""
from __future__ import annotations

import os
import shutil
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from sim.flip import State, advance_frame
from sim.sequence import Sequence, SequenceError, atomic_write_json, frame_name
from sim.transfer import sample_cells

from . import controls as ctl
from .guided import RESTORE_TOL, RESTORE_VELOCITY_TOL, levelset, restore_window, resimulate_window
from .locality import realised_change, surface_distance
from .keyframe import design_frame, edit_keyframe
from .simulate import id_arrays, state_from_frame
from .propagate import blend_window, window_start
from .preprocess import preprocess
from .errors import Terminated
from .session import Edit, Session, SessionError
from .simulate import sequence_model

MODES = ("keyframe", "preview", "full")


def controls_for(edit: Edit, model, frame, index: int, source: str) -> list[ctl.Control]:
    """An edit → control particles in cells: world points directly, screen input lifted (§4), patches loaded."""
    from .lift import LiftError, frame_rays, lift_drag, lift_stroke
    from .patches import PatchError, load_patch, patch_control
    from .camera import Camera

    h = model.grid.dx
    w = f"edits[{index}]"
    try:
        if edit.kind == "patch":
            V, F = load_patch(edit.mesh, np.array(edit.transform, dtype=np.float64), h)
            return [patch_control(V, F, h, edit.target)]
        if edit.camera is not None:
            cam = Camera(**edit.camera)
            scene = frame_rays(model, frame)
            if edit.kind == "stroke":
                return [lift_stroke(cam, np.array(edit.pixels, dtype=np.float64), model, frame, edit.target,
                                    edit.params.width, edit.params.depth_alpha, scene=scene)]
            return [ctl.drag(*lift_drag(cam, edit.source, edit.dest, model, frame, scene=scene))]
    except LiftError as e:
        raise SessionError(source, f"{w}.{e.field}", empty_target(edit, frame) or e.message) from None
    except PatchError as e:
        raise SessionError(source, f"{w}.mesh", e.message) from None
    if edit.kind == "stroke":
        pts = torch.tensor(edit.points, dtype=torch.float64)
        dist = frame.distance[edit.target]
        near = float(sample_cells(model.grid, dist, pts.to(dist.device, dist.dtype)).min())
        if near > STROKE_REACH and not empty_target(edit, frame):
            # out of every basis' reach the solve lowers E a little and moves nothing (as a screen stroke's
            # rays that pass no nearer than this are refused: liquidctl.lift)
            raise SessionError(source, f"{w}.points", f"the stroke lies {near:.3g} cells from the nearest "
                               f"{edit.target.replace('_', ' ')} liquid of frame {edit.frame} (at most "
                               f"{STROKE_REACH:g}); draw it on or next to the liquid")
        return [ctl.stroke(pts / h, edit.target)]
    start = torch.tensor(edit.source, dtype=torch.float64)
    near = float((frame.x.double() - start.to(frame.x.device)).norm(dim=1).min()) / h if frame.x.shape[0] else float("inf")
    if near > DRAG_REACH:
        # a drag moves the liquid at its start; from air it would drag whatever liquid the bases reach
        raise SessionError(source, f"{w}.from", f"no liquid at {list(edit.source)} in frame {edit.frame} "
                           f"(the nearest particle is {near:.3g} cells away, at most {DRAG_REACH:g})")
    return [ctl.drag(start / h, torch.tensor(edit.dest, dtype=torch.float64) / h)]


#: cells from the nearest particle a world-point drag may start (its ``from`` is on the liquid)
DRAG_REACH = 2.0
#: cells from its target liquid within which some point of a world-point stroke must lie (a screen
#: stroke's rays must pass as near: liquidctl.lift.lift_curve's ``reach``)
STROKE_REACH = 8.0


def empty_target(edit: Edit, frame) -> str | None:
    """Why a stroke or patch has nothing to pull, or None: its target subset (§4) of the preprocessed
    keyframe ``frame`` is empty (its solve then starts from distances to no liquid and cannot reduce
    them), most often because the opening took the whole keyframe out of the main body."""
    if edit.kind == "drag" or bool(frame.subsets[edit.target].any()):
        return None
    p = edit.params
    grid = f" of the {p.design_resolution}-cell design grid" if p.design_resolution else ""
    cells = f"{p.open_cells:g} cells{grid}"
    if not bool(frame.main.any()):
        why = (f"the opening of params.open_cells = {cells} removes all its liquid (thinner than about twice "
               "that); lower params.open_cells" + (" or raise params.design_resolution" if grid else ""))
    else:
        why = f"its main body (the opening of {cells}) has no {edit.target.replace('_', ' ')} particles"
    return f"frame {edit.frame} has no {edit.target} to edit: {why}"


def apply_edit(model, x: torch.Tensor, edit: Edit, index: int = 0, source: str = "<session>"):
    """One edit on frame particles x (N, d) m → (new x, report dict, solution dict or None).

    The edit is designed on its params' design grid (:func:`liquidctl.keyframe.design_model`) and the
    whole frame warped there. A solved edit replays from its θ: no preprocessing, lifting or solve.
    """
    if edit.solution is not None:
        theta = torch.tensor(edit.solution["theta"], dtype=torch.float64)
        res = edit_keyframe(model, x, [], edit.params, theta=theta)
    else:
        t0 = time.perf_counter()
        design, frame = design_frame(model, x, edit.params)
        controls = controls_for(edit, design, frame, index, source)
        lift_ms = (time.perf_counter() - t0) * 1e3
        res = edit_keyframe(model, x, controls, edit.params, frame=frame)
        res.report["preprocess_ms"] = lift_ms          # preprocessing + lifting / patch loading
    rep = res.report
    if edit.solution is None:
        ok = (torch.isfinite(res.x).all() and rep["objective_after"] < rep["objective_before"] * (1 - 1e-6))
        if not ok:
            why = empty_target(edit, frame) or "the solve did not reduce the objective"
            rep["status"] = f"failed: {why}; keyframe left unedited"
            return x, rep, None
        solution = {"theta": res.theta.tolist(), "report": {k: rep[k] for k in
                    ("iterations", "objective_before", "objective_after", "gradient_norm", "status")}}
    else:
        solution = edit.solution
    return res.x, rep, solution


def planned_frames(session: Session, n_frames: int, mode: str) -> int:
    """How many frames applying ``session`` writes (with repeats): what a progress bar counts."""
    total = 0
    for e in session.edits:
        after = n_frames - 1 - e.frame
        if e.params.restore > 0:          # at most the restore window (fewer when it splices back early)
            after = min(after, e.params.restore)
        if e.kind == "velocity":          # no window: the keyframe (counted by its "edit" report), then resumed
            total += after if mode == "full" else 1
            continue
        start = window_start(e.frame, e.params)
        total += {"keyframe": 1, "preview": e.frame - start, "full": (e.frame - start) + after}[mode]
    return total


class Frames:
    """The frames of the sequence being written: edited ones in the partial directory, the rest the parent's.

    The edit being applied writes to ``pending/frames`` (:mod:`liquidctl.journal`), read back from there by
    that edit; :meth:`commit` moves them into ``frames/`` when it ends, so until then the frames it started
    from are kept. With a ``journal`` every write is recorded (a resumable run).

    With sources or sinks, frames carry particle ids (``id``, ``next_id``): a frame warped in place keeps
    its own, a re-simulated one gets the run's (:func:`ids`, :meth:`write`)."""

    def __init__(self, parent: Sequence, new: Sequence, journal=None):
        from .journal import PENDING

        self.parent, self.new, self.journal = parent, new, journal
        self.replaced: set[int] = set()          # in new/frames: written by the edits finished so far
        self.pending: set[int] = set()           # in new/pending/frames: written by the edit being applied
        # shares the manifest: a frame read back is checked against the counts it records
        self.staged = Sequence(new.path / PENDING, new.manifest)
        (self.staged.path / "frames").mkdir(parents=True, exist_ok=True)
        self.clock = lambda: 0.0                 # ms spent on the edit being applied, for the journal
        # the new sequence checks each frame read back against its own per-frame counts: its own copy of
        # the parent's stats, kept current as frames are written (a re-simulated frame of a scene with
        # sources or sinks may hold another count, and a later edit reads it)
        new.manifest["stats"] = [dict(st) if isinstance(st, dict) else st for st in parent.manifest.get("stats", [])]

    def _file(self, k: int) -> dict:
        if k in self.pending:
            return self.staged.read_frame_file(k)
        return self.new.read_frame_file(k) if k in self.replaced else self.parent.read_frame(k)

    def read(self, k: int):
        f = self._file(k)
        return torch.from_numpy(np.ascontiguousarray(f["x"])), torch.from_numpy(np.ascontiguousarray(f["v"]))

    def ids(self, k: int):
        """Frame k's particle ids (N,) int64 and next_id, or (None, 0) for a sequence without them."""
        f = self._file(k)
        if "id" not in f:
            return None, 0
        st = state_from_frame(f, 0.0)
        return st.id, st.next_id

    def write(self, k: int, x: torch.Tensor, v: torch.Tensor, ids=None, next_id: int = 0,
              stats: dict | None = None) -> None:
        """Write frame k; ``ids``/``next_id``: its particle ids (a State's), if the sequence has them;
        ``stats``: a re-simulated frame's own (:func:`sim.flip.frame_stats`), in place of its parent's."""
        extra = {} if ids is None else id_arrays(State(x, v, 0.0, ids, next_id))
        self.staged.write_frame(k, x.cpu().numpy(), v.cpu().numpy(), **extra)
        self._record(k, int(x.shape[0]), stats)
        if self.journal is not None:
            self.journal.wrote(k, int(x.shape[0]), stats, self.clock())

    def _record(self, k: int, particles: int, stats: dict | None) -> None:
        self.pending.add(k)
        st = self.new.manifest["stats"]
        if stats is not None:
            # a parent's list may stop short (a hand-made sequence): the frames between have no record
            st.extend([None] * (k + 1 - len(st)))
            st[k] = dict(stats)
        elif k < len(st) and isinstance(st[k], dict):
            st[k] = dict(st[k], particles=particles)

    def written(self, k: int, t: float) -> State | None:
        """Frame k as the edit being applied wrote it in an interrupted run (its state at time t s), now
        counted as written by this run too; None if that run did not write it."""
        got = None if self.journal is None else self.journal.written(k)
        if got is None:
            return None
        self._record(k, *got)
        return state_from_frame(self.staged.read_frame_file(k), t)

    def take_up(self, written: dict) -> None:
        """An edit that an interrupted run finished: its frames ({frame: [particles, stats]}, in
        ``frames/``) and their stats, as when it wrote them."""
        for k, (particles, stats) in written.items():
            self._record(int(k), particles, stats)
        self.replaced |= self.pending
        self.pending = set()

    def write_warped(self, k: int, x: torch.Tensor) -> None:
        """Frame k's own particles moved to x (same order): its velocities and ids are kept."""
        ids, next_id = self.ids(k)
        self.write(k, x, self.read(k)[1], ids, next_id)

    def write_state(self, k: int, state: State, stats: dict | None = None) -> None:
        self.write(k, state.x, state.v, state.id, state.next_id, stats)

    def commit(self, entry: dict) -> None:
        """The edit being applied ended: its frames join the replaced ones (``entry``: its journal record)."""
        from .journal import move_pending

        self.replaced |= self.pending
        self.pending = set()
        if self.journal is not None:
            self.journal.finish(entry)
        else:
            move_pending(self.new.path)


def _propagate(model, scene, frames: Frames, edit: Edit, theta: torch.Tensor, x_key: torch.Tensor,
               mode: str, n_frames: int, progress) -> dict:
    """§5: blend the window, and in ``full`` mode re-simulate it under ghost forces and resume."""
    K, p = edit.frame, edit.params
    fps = float(scene.fps)
    start = window_start(K, p)
    t0 = time.perf_counter()
    targets = {K: x_key}
    for k, xk in blend_window(model, p, theta, K, frames.read, fps):
        if k <= start:
            break
        targets[k] = xk
    blend_ms = (time.perf_counter() - t0) * 1e3
    info = {"window": [start, K], "blend_ms": blend_ms,
            "blend_ms_per_frame": blend_ms / max(1, len(targets) - 1)}
    if mode == "preview":
        for k, xk in targets.items():
            frames.write_warped(k, xk)
        return info
    x_in_K, v_in_K = frames.read(K)          # the frame K this edit was made on (the restore's first target)
    # frames an interrupted run of this edit wrote (a resumable run) are taken up, not simulated again
    kept = [j for j in range(start + 1, K + 1) if frames.journal and frames.journal.written(j)]
    t1 = time.perf_counter()
    state = resimulate_window(model, frames.read, targets, start, K, fps,
                              write=frames.write_state, progress=progress, open_cells=p.open_cells,
                              read_ids=frames.ids if scene.has_ids else None, written=frames.written)
    # with frames kept, guided_ms is this run's (their targets rebuilt, the other frames simulated)
    guided_ms = (time.perf_counter() - t1) * 1e3
    if kept:
        info["resumed_after_frame"] = kept[-1]
    h = model.grid.dx
    phi_key, phi_got = levelset(model, x_key), levelset(model, state.x)
    parent_K = levelset(model, x_in_K)
    real = realised_change(parent_K, phi_key, phi_got, h)
    simulated = K - start - len(kept)       # none: the interrupted run had written the whole window
    info.update(guided_ms=guided_ms,
                guided_ms_per_frame=None if kept and not simulated else guided_ms / max(1, simulated),
                guided_distance_to_keyframe=surface_distance(phi_got, phi_key, h),
                parent_distance_to_keyframe=surface_distance(parent_K, phi_key, h),
                realised_fraction=real["fraction"])
    info.update(_resume(model, scene, frames, K, p, state, (x_in_K, v_in_K), n_frames, progress, start + 1))
    return info


def _resume(model, scene, frames: Frames, K: int, p, state: State, parent_K: tuple, n_frames: int, progress,
            first_changed: int) -> dict:
    """From the edited state at K: the restore window (``p.restore`` > 0; ``parent_K`` the frame K (x, v)
    before the edit) and the simulation resumed to the end. Returns resimulate_ms, restore, changed_frames
    ([first_changed, last frame written])."""
    fps = float(scene.fps)
    info = {}
    t2 = time.perf_counter()
    resume = K + 1
    if p.restore > 0:
        # the velocity tolerance scales with the surface's (0.1 cells a frame at the default 0.5 cells)
        tols = dict(tol=p.restore_tol, vtol=p.restore_tol * RESTORE_VELOCITY_TOL / RESTORE_TOL)
        state, rrep = restore_window(model, state, frames.read, K, p.restore, n_frames - 1, fps, parent_K, **tols,
                                     write=frames.write_state, progress=progress, open_cells=p.open_cells,
                                     read_ids=frames.ids if scene.has_ids else None)
        rrep["restore_ms"] = (time.perf_counter() - t2) * 1e3
        info["restore"] = rrep
        if rrep["splice"] is not None:
            # frames splice … end stay what they were before this edit (guided.py: the splice rule)
            info["changed_frames"] = [first_changed, rrep["splice"] - 1]
            return info
        resume = min(K + p.restore, n_frames - 1) + 1
        t2 = time.perf_counter()
    for j in range(resume, n_frames):
        state, stats = advance_frame(state, model, j / fps)
        frames.write_state(j, state, stats)
        if progress:
            progress("resimulate", j)
    info["resimulate_ms"] = (time.perf_counter() - t2) * 1e3
    info["changed_frames"] = [first_changed, n_frames - 1]
    return info


def velocity_region(edit: Edit, model, x: torch.Tensor, index: int, source: str) -> torch.Tensor:
    """A velocity edit's brushed region → (M, d) world points (m): its points, or in 3D its pixels lifted
    to the first liquid-surface hit of each pixel's ray (as a screen drag's ``from``; pixels whose ray
    meets a solid first or nothing are left out)."""
    if edit.camera is None:
        return torch.tensor(edit.region, dtype=torch.float64)
    from .lift import LIQUID, LiftError, first_hit, ray_scene, rays
    from .camera import Camera

    w = f"edits[{index}]"
    try:
        scene = ray_scene(model, preprocess(model, x, edit.params.open_cells))
    except LiftError as e:
        raise SessionError(source, f"{w}.{e.field}", e.message) from None
    o, d = rays(Camera(**edit.camera), np.asarray(edit.pixels, dtype=np.float64))
    t, name = first_hit(scene, o, d)
    hit = name == LIQUID
    if not hit.any():
        raise SessionError(source, f"{w}.region", "no pixel's ray hits the liquid first")
    return torch.as_tensor(o[hit] + t[hit, None] * d[hit], dtype=torch.float64)


def apply_velocity_edit(model, x: torch.Tensor, v: torch.Tensor, edit: Edit, index: int = 0,
                        source: str = "<session>"):
    """A velocity edit on frame K's particles (x, v) (N, d) → (new v (N, d) m/s, report dict).

    ``model`` posed at K. The positions are not changed, so no frame before K needs a blend
    (§5.1 blends *shapes* back in time so a deformed keyframe does not pop; here frame K is where the
    parent's liquid is, the edit is an impulse at K, and the frames before it stay the parent's own).
    Raises :class:`SessionError` (``edits[i].region``) when no liquid lies in the region's core.
    """
    from .velocity_edit import velocity_edit

    region = velocity_region(edit, model, x, index, source)
    try:
        res = velocity_edit(model, x, v, region.to(torch.float64), edit.velocity, edit.params.radius)
    except ValueError as e:
        raise SessionError(source, f"edits[{index}].region", str(e)) from None
    return res.v, dict(res.report, region_points=int(region.shape[0]))


def _velocity(model, scene, frames: Frames, e: Edit, i: int, source: str, x: torch.Tensor, v: torch.Tensor,
              mode: str, n_frames: int, progress) -> dict:
    """A velocity edit at K: frame K gets the new velocities (same positions, same ids); in ``full`` mode
    the simulation resumes from it (with ``restore``, pulled back to the parent after it). The frames
    before K are the parent's, untouched in every mode: no window is blended (see apply_velocity_edit),
    so ``preview`` writes the keyframe alone, like ``keyframe``."""
    K = e.frame
    v_new, rep = apply_velocity_edit(model.at(K / float(scene.fps)), x, v, e, i, source)
    rep = dict(rep, edit=i, frame=K, kind=e.kind)
    ids, next_id = frames.ids(K)
    frames.write(K, x, v_new, ids, next_id)
    rep["changed_frames"] = [K, K]
    if mode == "full":
        state = State(x, v_new, K / float(scene.fps), ids, next_id)
        rep.update(_resume(model, scene, frames, K, e.params, state, (x, v), n_frames, progress, K))
    return rep


def _link_or_copy(src: Path, dst: Path) -> None:
    # a resumed run may find the link, or a copy torn by the kill, there already
    dst.unlink(missing_ok=True)
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def edit_sequence(seq: Sequence, session: Session, out: Path, mode: str = "full", progress=None,
                  require_success: bool = False, until: int | None = None, resume: bool = False) -> dict:
    """Apply ``session`` to ``seq`` into the new sequence ``out``; returns the report.

    ``resume``: the run keeps a journal (:mod:`liquidctl.journal`) and, interrupted, leaves its partial
    directory; a later resumable run with the same input, edits, mode and ``until`` takes it up where it
    stopped (at the edit being applied, in a guided window at its last written frame), giving the frames
    of a run never interrupted.

    ``until``: write frames 0 … until − 1 only (every edit's keyframe below it): the edits' own
    frames, and no frame re-simulated after that; the output is then incomplete and ``simulate
    --resume`` goes on from its last frame to the same frames as without ``until`` (the editor hands
    them to its background simulation).

    Edits are applied in frame order (stable: edits of one frame in the file's order); the saved
    session keeps the file's order, which is the user's history. In ``full`` mode an edit with
    ``restore`` > 0 hands the frames from its splice on back unchanged (guided.py, the splice rule).
    An edit whose keyframe an earlier-applied edit re-simulated is solved again on the new frame from
    its controls (its stored solution is not replayed; ``resolved_on_new_frames`` in its report) when
    that edit restores, or when it comes later in the history — then the stored solution was made on
    frames without it. With ``require_success`` a run in which every edit failed writes nothing and
    raises :class:`SessionError` naming the failed edits.
    """
    from .journal import DESIGN, JOURNAL, PENDING, Journal, run_key
    from .outputs import adopt_stale, check_out, clean_stale, mark_partial, unmark

    out = Path(out)
    if mode not in MODES:
        raise ValueError(f"unknown mode {mode!r}")
    if out.exists():
        raise SequenceError(out, "out", "exists (an edit never overwrites; choose a new --out)")
    check_out(out, inputs=[seq.path])
    scene, model = sequence_model(seq)
    n = seq.frames_written if until is None else min(seq.frames_written, until)
    if any(e.frame >= n for e in session.edits):
        raise ValueError(f"edit_sequence: until={until} leaves out an edit's keyframe")
    key = run_key(seq, session, mode, until) if resume else None
    # only partial directories this program marked, whose process is gone, are taken up or removed
    tmp = None
    if resume:
        tmp = adopt_stale(out, lambda path: Journal.read(path, key) is not None)
    else:
        clean_stale(out)
    journal = Journal.read(tmp, key) if tmp is not None else None
    manifest = dict(seq.manifest)
    manifest.update(parent=str(seq.path.resolve()), session="session.json", complete=False, frames_written=0,
                    edit_mode=mode)
    if journal is None:
        tmp = out.parent / f".{out.name}.partial-{os.getpid()}"
        new = Sequence.create(tmp, manifest)
        mark_partial(tmp)
    else:
        journal.recover()
        new = Sequence(tmp, manifest)
    reports = []
    # (index, K, last frame it re-simulated, restores) of the full-mode edits applied so far
    resimulated = []
    try:
        if resume and journal is None:
            journal = Journal.new(tmp, key)
        frames = Frames(seq, new, journal)
        for (i, e), d in zip(session.in_frame_order(), journal.done if journal is not None else []):
            # finished by the interrupted run: its report, solution and frames (with their stats) are kept
            frames.take_up(d["frames"])
            reports.append(d["report"])
            e.solution = d["solution"]
            if d["resimulated"] is not None:
                resimulated.append(tuple(d["resimulated"]))
            if progress:
                for k in d["frames"] if mode == "full" else ():
                    progress("kept", int(k))        # (the other modes count an edit's frames with it)
                progress("edit", d["report"])
        for pos, (i, e) in enumerate(session.in_frame_order()):
            if pos < len(reports):
                continue
            cur = journal.current if journal is not None else None
            t0 = time.perf_counter() - (cur.get("ms", 0.0) if cur else 0.0) / 1e3
            if journal is not None and cur is None:
                journal.begin(pos)
            frames.clock = lambda: (time.perf_counter() - t0) * 1e3
            x, v = frames.read(e.frame)
            # a keyframe that an edit applied before it re-simulated, where that edit restores or was made
            # after this one (so this one's stored solution was made on other frames): solve it again from
            # its controls (world points, or pixels lifted on the new frame)
            resolve = any(k < e.frame <= last and (restores or j > i) for j, k, last, restores in resimulated)
            todo = replace(e, solution=None) if resolve and e.solution is not None else e
            if e.kind == "velocity":
                rep = _velocity(model, scene, frames, e, i, session.source, x, v, mode, n, progress)
                rep.update(resolved_on_new_frames=resolve, total_ms=(time.perf_counter() - t0) * 1e3)
                done = (i, e.frame, rep["changed_frames"][1], e.params.restore > 0) if mode == "full" else None
            else:
                if cur is not None and "solution" in cur:
                    # designed by the interrupted run: its keyframe as it was, not a replay of θ
                    x_new, rep, sol = torch.from_numpy(journal.design()), cur["report"], cur["solution"]
                else:
                    # the keyframe designer sees the solids at the keyframe's pose (ramp eq. 4, no-penetration, B)
                    x_new, rep, sol = apply_edit(model.at(e.frame / float(scene.fps)), x, todo, i, session.source)
                    rep = dict(rep, edit=i, frame=e.frame, kind=e.kind, resolved_on_new_frames=resolve)
                    if journal is not None and sol is not None:
                        journal.designed(rep, sol, x_new.cpu().numpy(), frames.clock())
                done = None
                if sol is not None:
                    e.solution = sol
                    if mode == "keyframe":
                        frames.write_warped(e.frame, x_new)
                    else:
                        theta = torch.tensor(sol["theta"], dtype=torch.float64)
                        rep = dict(rep, **_propagate(model, scene, frames, e, theta, x_new, mode, n, progress))
                        if mode == "full":
                            done = (i, e.frame, rep["changed_frames"][1], e.params.restore > 0)
                rep["total_ms"] = (time.perf_counter() - t0) * 1e3
            if done is not None:
                resimulated.append(done)
            frames.commit({"report": rep, "solution": e.solution, "resimulated": done})
            reports.append(rep)
            if progress:
                progress("edit", rep)
        failed = [r for r in reports if str(r.get("status", "")).startswith("failed")]
        if require_success and reports and len(failed) == len(reports):
            why = failed[0]["status"].removeprefix("failed: ")
            raise SessionError(session.source, ", ".join(f"edits[{r['edit']}]" for r in failed),
                               f"every edit failed (edits[{failed[0]['edit']}]: {why}); nothing written")
        for k in range(n):
            if k not in frames.replaced:
                seq.read_frame(k)          # refuse to pass on a torn parent frame
                _link_or_copy(seq.path / "frames" / frame_name(k), tmp / "frames" / frame_name(k))
        session.save(tmp / "session.json")
        report = {"mode": mode, "edits": reports}
        atomic_write_json(tmp / "report.json", report)
        # the parent's per-frame stats, with the particle counts of the frames written here, and a
        # re-simulated frame's own (Frames.write keeps them)
        new.manifest["stats"] = new.manifest["stats"][:n]
        new.finish_frame(n - 1)
        shutil.rmtree(tmp / PENDING)
        (tmp / DESIGN).unlink(missing_ok=True)
        (tmp / JOURNAL).unlink(missing_ok=True)     # last: a kill before it leaves a run to take up
        unmark(tmp)
        os.replace(tmp, out)
    except BaseException as exc:
        # a resumable run stopped by a signal or Ctrl+C, or by what a rerun may not meet again (a full
        # disk, memory), leaves its work for the next one (:func:`liquidctl.outputs.adopt_stale`); an
        # error in the input or the program would only come again
        if journal is None or not isinstance(exc, (KeyboardInterrupt, Terminated, OSError, MemoryError,
                                                   torch.OutOfMemoryError)):
            shutil.rmtree(tmp, ignore_errors=True)
        raise
    return report
