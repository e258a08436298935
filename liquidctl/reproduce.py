"""Reproducing the paper's four scenes (§7, Fig. 1, 16–19, Table 1): ``liquidctl reproduce``.

For a scene NAME of :data:`SCENES` this simulates the built-in scene (at a preview resolution by
default, at the paper's Table 1 grid with ``full``), applies its edit session
``scripts/reproduce/NAME_session.json`` in the full mode of ``liquidctl edit`` (keyframe design,
blend, guided re-simulation, resume), renders the keyframes before and after from the paper's
viewpoint and a side-by-side mp4, measures what the edit was meant to do, and writes
``DIR/table.json`` with Table 1's columns per edit.

The edits of one keyframe form one *pass* (Fig. 18's two editing passes): each pass is applied to the
result of the previous one, so its "before" image is the frame the user sketched on (Fig. 18 (c) is the
result of the first pass) and its "after" the deformed keyframe. The sequences go to
``DIR/NAME/parent``, ``DIR/NAME/pass1`` …; the last pass is the edited animation.

Table 1's columns: ``grid`` (cells, x×y×z with y up), ``particles`` (in the keyframe the edit applies
to), ``downsampled`` (the particles the edit was designed with on a coarser design grid,
:func:`liquidctl.keyframe.design_set`, else the §6 preview set of that keyframe: one particle per
2×2×2 cells of liquid, :func:`liquidctl.preprocess.downsample`), ``iterations`` (Levenberg–Marquardt), ``opt_ms`` (the solve)
and ``warp_ms`` (the post-warp of the keyframe's particles), the last three from the edit's report.
"""
from __future__ import annotations

import json
import math
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from .errors import InputError

ROOT = Path(__file__).resolve().parents[1]
SESSIONS = ROOT / "scripts" / "reproduce"
COLUMNS = ("scene", "grid", "particles", "downsampled", "iterations", "opt_ms", "warp_ms")

# The paper's Table 1 (i7 920 CPU, GTX 560Ti GPU): grid, input particles (M), downsampled (K), iterations,
# optimisation and warp time. Spirits has no particle counts in the paper ("NA"); its times are minutes.
PAPER_TABLE = {
    "washer": ("240x32x160", 1.2e6, 20.1e3, 27, 1500.0, 120.0),
    "lighthouse": ("320x320x64", 4.48e6, 72.3e3, 32, 2300.0, 450.0),
    "waterfall": ("240x160x400", 0.6e6, 7.1e3, 50, 5700.0, 30.0),
    "spirits": ("200x200x300", None, None, 65, 300e3, 180e3),
}


@dataclass(frozen=True)
class Reproduction:
    """One scene's reproduction. ``preview``: cells along the longest axis of the default run (the
    paper's grid is the built-in's own); ``camera``: the paper's viewpoint (the sessions' strokes were
    drawn in it; metres, degrees, pixels); ``effect``: what the edit is meant to change, measured by
    :func:`measure` on the keyframe before and after (``kind``, and its region in metres; with
    ``pass_boxes``, pass p is meant to fill box p)."""

    name: str
    figure: str
    preview: int
    camera: dict
    effect: dict = field(default_factory=dict)

    @property
    def session(self) -> Path:
        return SESSIONS / f"{self.name}_session.json"


SCENES = {
    "washer": Reproduction(
        "washer", "Fig. 16", 60,
        {"eye": [0.6, 0.62, 2.1], "target": [0.6, 0.36, 0.08], "up": [0.0, 1.0, 0.0], "fov_deg": 30.0,
         "width": 960, "height": 640},
        # liquid in the spin tub, right of the partition (x > 0.72 m)
        {"kind": "volume_in", "box": {"min": [0.72, 0.0, 0.0], "max": [1.2, 0.8, 0.16]},
         "label": "liquid in the spin tub (m^3)"}),
    "lighthouse": Reproduction(
        "lighthouse", "Fig. 17", 64,
        {"eye": [0.6, 1.1, 3.9], "target": [2.2, 0.3, 1.6], "up": [0.0, 1.0, 0.0], "fov_deg": 40.0,
         "width": 960, "height": 600},
        # the highest liquid within 0.35 m of the tower's axis (x 2.55, z 1.6)
        {"kind": "height_near", "center": [2.55, 1.6], "radius": 0.35,
         "label": "liquid height at the lighthouse (m)"}),
    "waterfall": Reproduction(
        "waterfall", "Fig. 18", 60,
        {"eye": [1.5, 1.4, 3.6], "target": [0.6, 0.9, 0.4], "up": [0.0, 1.0, 0.0], "fov_deg": 42.0,
         "width": 720, "height": 900},
        # liquid in the middle and the bottom box (their insides)
        {"kind": "volume_in", "box": {"min": [0.05, 0.1, 0.15], "max": [1.15, 0.95, 0.65]},
         "boxes": [{"min": [0.85, 0.75, 0.2], "max": [1.1, 0.95, 0.6]},
                   {"min": [0.1, 0.15, 0.2], "max": [0.45, 0.4, 0.6]}],
         "label": "liquid in the lower boxes (m^3)", "pass_boxes": True}),
    "spirits": Reproduction(
        "spirits", "Fig. 19", 40,
        {"eye": [0.5, 1.1, 2.6], "target": [0.5, 0.45, 0.5], "up": [0.0, 1.0, 0.0], "fov_deg": 40.0,
         "width": 800, "height": 800},
        # how far the liquid surface is from each pass's patch (its placed vertices): it should close in
        {"kind": "patch_distance", "label": "distance of the surface to the patch (m)"}),
}


def names() -> list[str]:
    return list(SCENES)


@dataclass
class Pass:
    frame: int
    edits: list          # (index in the session file, Edit)


def passes(session) -> list[Pass]:
    """The session's edits grouped by keyframe, in frame order (one pass per keyframe)."""
    out: list[Pass] = []
    for i, e in session.in_frame_order():
        if out and out[-1].frame == e.frame:
            out[-1].edits.append((i, e))
        else:
            out.append(Pass(e.frame, [(i, e)]))
    return out


def measure(effect: dict, model, x: np.ndarray) -> float:
    """The scene's effect measure on frame particles x (N, 3) m (see :data:`SCENES`).

    ``volume_in``: liquid volume (m³) inside ``box`` (or the union of ``boxes``; particles × dx³ /
    particles_per_cell);
    ``height_near``: the highest liquid particle (m) within ``radius`` of the vertical axis through
    ``center`` (x, z); ``patch_distance``: mean distance (m) from ``points`` (P, 3) to the liquid surface."""
    kind = effect["kind"]
    if kind == "volume_in":
        inside = np.zeros(len(x), dtype=bool)
        for b in effect.get("boxes", [effect["box"]]):
            inside |= ((x >= np.asarray(b["min"])) & (x <= np.asarray(b["max"]))).all(1)
        return int(inside.sum()) * model.grid.dx ** 3 / model.params.rest_particles_per_cell()
    if kind == "height_near":
        c = np.asarray(effect["center"])
        near = np.hypot(x[:, 0] - c[0], x[:, 2] - c[1]) < effect["radius"]
        return float(x[near, 1].max()) if near.any() else 0.0
    if kind == "patch_distance":
        from sim.levelset import particle_levelset, redistance
        from sim.transfer import sample_cells

        grid = model.grid
        # redistanced over the whole grid: a band (8 cells: 10 cm at spirits' --resolution 120) leaves
        # points past it at the far value (FAR cells), which the mean turned into 1.59 m for the face
        phi = redistance(particle_levelset(grid, torch.from_numpy(x)), grid.dx)
        pts = torch.tensor(effect["points"], dtype=phi.dtype)
        return float(sample_cells(grid, phi, pts).abs().mean())
    raise ValueError(f"unknown effect {kind!r}")


def effect_entry(p_i: int, frame: int, effect: dict, model, judge: tuple[str, ...],
                 **frames: np.ndarray) -> dict:
    """One ``summary.json`` effect: the measure on each named frame's particles (N, 3) m, and with several
    ``boxes`` each box's volume too (``by_box``, in the effect's order), since their union hides which box
    an edit fills; ``falls_short``: which of the ``judge`` tags :func:`shortfalls` finds wanting."""
    entry = {"pass": p_i, "frame": frame, "measure": effect["label"]}
    entry.update({tag: measure(effect, model, x) for tag, x in frames.items()})
    boxes = effect.get("boxes", [])
    if len(boxes) > 1:
        entry["by_box"] = {tag: [measure(dict(effect, boxes=[b]), model, x) for b in boxes]
                           for tag, x in frames.items()}
    entry["falls_short"] = shortfalls(entry, effect, judge)
    return entry


def shortfalls(entry: dict, effect: dict, judge: tuple[str, ...]) -> list[str]:
    """The ``judge`` tags of an effect entry (``designed``, ``after``) whose measure did not move from
    ``before`` the way the edit means: up for a volume or a height, down for a patch distance. With the
    effect's ``pass_boxes``, pass p is judged on box p alone (the waterfall fills its boxes in turn)."""
    if effect.get("pass_boxes"):
        values = {tag: v[entry["pass"] - 1] for tag, v in entry["by_box"].items()}
    else:
        values = {tag: entry[tag] for tag in ("before", "designed", "after") if tag in entry}
    lower = effect["kind"] == "patch_distance"
    b = values["before"]
    return [tag for tag in judge if not (values[tag] < b if lower else values[tag] > b)]


def shortfall_words(tags: list[str]) -> str:
    return " and ".join({"designed": "the designed keyframe", "after": "the re-simulation"}[t] for t in tags)


def shortfall_lines(out: Path, names: list[str]) -> list[str]:
    """One line per effect entry in ``out/NAME/summary.json`` that fell short (:func:`shortfalls`)."""
    return [f"{name} pass {e['pass']} (frame {e['frame']}): {e['measure']} falls short in "
            f"{shortfall_words(e['falls_short'])}"
            for name in names for e in json.loads((Path(out) / name / "summary.json").read_text())["effects"]
            if e["falls_short"]]


# ----------------------------------------------------------------------------- checks
def check_request(name: str | None, all_: bool, resolution: int | None, full: bool, frames: int | None,
                  width: int) -> list[str]:
    """The scenes a request names, or InputError (one line) for bad input."""
    if all_ and name:
        raise InputError(f"reproduce: give a scene name or --all, not both (got {name!r} and --all)")
    if not all_ and not name:
        raise InputError(f"reproduce: name a scene ({', '.join(SCENES)}) or give --all")
    if name and name not in SCENES:
        raise InputError(f"reproduce: unknown scene {name!r}; the paper's scenes are {', '.join(SCENES)}")
    if full and resolution is not None:
        raise InputError("--resolution: --full runs the paper's grids; give one or the other")
    if resolution is not None and not 2 <= resolution <= 4096:
        raise InputError(f"--resolution: must be in 2..4096 cells, got {resolution}")
    if frames is not None and frames < 2:
        raise InputError(f"--frames: must be >= 2, got {frames}")
    if not 16 <= width <= 4096:
        raise InputError(f"--width: must be in 16..4096 pixels, got {width}")
    return list(SCENES) if all_ else [name]


def load(rep: Reproduction, full: bool, resolution: int | None, frames: int | None):
    """(scene, session) of a reproduction, validated; the session against the scene's model."""
    from sim.scene import load_scene

    from .session import RANGES, load_session

    res = None if full else (resolution or rep.preview)
    scene = load_scene(rep.name, res, frames)
    last = max(e.get("frame", 0) for e in json.loads(rep.session.read_text())["edits"])
    if frames is not None and frames <= last:
        raise InputError(f"--frames: {rep.name}'s session edits frame {last}; it needs at least {last + 1} frames")
    # checked against the scene's solids at each edit's pose (frame / fps)
    session = load_session(rep.session, scene.model(), scene.frames, float(scene.fps))
    session = at_grid(session, max(1.0, max(scene.size) / rep.preview / scene.dx), rep.preview)
    # the passes save and reload the scaled session: a length past its range would fail after the run
    for e in session.edits:
        for k in CELL_LENGTHS:
            hi = RANGES[k][1]
            if getattr(e.params, k) > hi:
                raise InputError(f"--resolution: {rep.name}'s session {k} scales to {getattr(e.params, k):.3g} "
                                 f"cells at this grid (at most {hi:g}); use a coarser grid")
    return scene, session


#: the parameters of an edit designed on the simulation's own grid that are lengths in cells and scale with
#: it (a velocity edit's reach; f0, a rate per cell, goes the other way). The opening of §4 (the paper's is
#: 3 cells at every grid), the solid ramp and the tolerances stay in cells: they are about what the grid
#: resolves, not the edit's reach
CELL_LENGTHS = ("radius",)


def at_grid(session, scale: float, preview: int):
    """The session (authored on the preview grid, ``preview`` cells along the longest axis) for a grid
    whose cells are ``1/scale`` the preview's.

    Strokes and drags are designed on the preview's grid (``design_resolution``, the paper's design on
    a quarter of the simulation's cells per axis: Table 1), so they run as authored: with their lengths
    scaled instead, at the paper's grid the washer's splash stopped short of the partition's top.
    Patches carry detail the finer grid resolves (Table 1 has no downsampled set for the spirits, whose
    patches the paper designs on the full grid): they are designed on the grid itself with f0 over
    ``scale``, so their bases reach as far in metres. A velocity edit's ``radius`` (cells) times ``scale``.
    :func:`load` does not scale down: on a grid coarser than the preview the same metres are fewer
    cells than the stroke patch and the bases resolve (the lighthouse's stroke at the tests' 28 cells
    then no longer raises its wave)."""
    from dataclasses import replace

    from .session import Session

    if scale == 1:
        return session
    edits = []
    for e in session.edits:
        p = e.params
        if e.kind in ("stroke", "drag"):
            changed = {"design_resolution": preview}
        elif e.kind == "patch":
            changed = {"f0": p.f0 / scale}
        else:
            changed = {k: getattr(p, k) * scale for k in CELL_LENGTHS}
        # the pass's saved session records what ran, so its replay (from θ) warps the same way
        raw = dict(e.raw, params={**e.raw.get("params", {}), **changed})
        edits.append(replace(e, params=replace(p, **changed), raw=raw))
    return Session(edits, session.source)


# ----------------------------------------------------------------------------- running
def frame_lines(log, last: int):
    """What ``--progress`` prints, through ``log``: a simulation's ``progress(i, stats)`` callback, one
    line per frame written (its sub-steps and seconds), and an edit's ``progress(stage, j)`` one (each
    edit solved, the frames it guides, restores or re-simulates, with the seconds since the line before)."""
    since, first = [time.perf_counter()], [True]

    def simulated(i, stats):
        log(f"frame {i}/{last} simulated ({stats['substeps']} sub-steps, {stats['seconds']:.1f} s)")
        since[0] = time.perf_counter()

    def edited(stage, rep):
        now = time.perf_counter()
        took = f"{now - since[0]:.1f} s" + (" since the edits began" if first[0] else "")
        if stage == "edit":
            log(f"edit {rep['edit']} at frame {rep['frame']}: {rep.get('status')}, {rep.get('iterations', 0)} "
                f"iterations ({took})")
        else:
            what = {"resimulate": "re-simulated", "kept": "kept from the interrupted run"}.get(stage, stage)
            log(f"frame {rep}/{last} {what} ({took})")
        since[0], first[0] = now, False

    return simulated, edited


def reproduce(name: str, out: Path, full: bool = False, resolution: int | None = None, frames: int | None = None,
              width: int = 640, video: bool = True, gallery: Path | None = None, log=print,
              progress: bool = False) -> list[dict]:
    """Run one reproduction into ``out/NAME``; returns its rows of Table 1 (one per edit). ``progress``:
    also a line per frame simulated or edited (:func:`frame_lines`; a paper-grid run takes hours)."""
    from liquidctl.simulate import simulate
    from sim.sequence import Sequence, atomic_write_json

    from .edit import sequence_model
    from .session import Session

    rep = SCENES[name]
    scene, session = load(rep, full, resolution, frames)
    root = Path(out) / name
    root.mkdir(parents=True, exist_ok=True)
    grid = "x".join(map(str, scene.shape))
    log(f"{name}: grid {grid} (dx {scene.dx:g} m), {scene.frames} frames at {scene.fps:g} fps")
    t0 = time.perf_counter()
    _drop_stale_parent(root / "parent", root, scene)
    lines = frame_lines(lambda msg: log(f"{name} parent: {msg}"), scene.frames - 1)[0] if progress else None
    seq = simulate(scene, root / "parent", resume=True, progress=lines)   # a finished parent of the same scene is reused
    times = {"simulate_s": time.perf_counter() - t0}
    parent = seq
    rows, effects, keyframes = [], [], []
    _, model = sequence_model(seq)
    fps = float(scene.fps)
    for p_i, ps in enumerate(passes(session), 1):
        dest = root / f"pass{p_i}"
        sub = Session([e for _, e in ps.edits], session.source)
        x_in = seq.read_frame(ps.frame)["x"]
        posed = model.at(ps.frame / fps)                 # the solids at the keyframe's pose
        # Table 1's downsampled particles: the design set an edit on a design grid reports, else the §6
        # preview set of the keyframe
        plain = [e for _, e in ps.edits if not e.params.design_resolution]
        down = _downsampled(posed, x_in, plain[0].params.open_cells) if plain else None
        done = finished_pass(dest, seq, sub)
        if done is not None:                       # this pass of an earlier run, on the same input
            report, times[f"pass{p_i}_s"] = done["report"], done["seconds"]
            log(f"{name} pass {p_i}: reused {dest} (finished earlier on the same input; remove it to run it again)")
        else:
            report, times[f"pass{p_i}_s"] = run_pass(scene, seq, sub, ps.frame, dest, root,
                                                     lambda msg: log(f"{name} pass {p_i}: {msg}"), progress)
        new = Sequence.open(dest)
        x_out = new.read_frame(ps.frame)["x"]
        x_design = designed_keyframe(posed, x_in, dest / "session.json")
        for (i, e), r in zip(ps.edits, report["edits"]):
            rows.append({"scene": name, "grid": grid, "particles": int(len(x_in)),
                         "downsampled": r["design_particles"] if e.params.design_resolution else down,
                         "iterations": int(r.get("iterations", 0)), "opt_ms": float(r.get("solve_ms", 0.0)),
                         "warp_ms": float(r["warp_ms"]), "edit": i, "frame": e.frame, "kind": e.kind,
                         "status": r.get("status"), "volume_change": r.get("volume_change"),
                         "guided_distance_to_keyframe": r.get("guided_distance_to_keyframe"),
                         "parent_distance_to_keyframe": r.get("parent_distance_to_keyframe")})
        if rep.effect:
            eff = rep.effect
            if eff["kind"] == "patch_distance":         # this pass's patches, placed
                eff = dict(eff, points=_patch_points([e for _, e in ps.edits]))
            # a volume's liquid may be in the air at the keyframe and land after it: its re-simulation
            # is judged at the end; a height (the crest at the tower) at the keyframe too, and a patch,
            # which shapes its keyframe only, there alone
            at_end = eff["kind"] != "patch_distance"
            judge = ("designed",) if eff["kind"] == "volume_in" else ("designed", "after")
            effects.append(effect_entry(p_i, ps.frame, eff, model, judge, before=x_in, after=x_out, designed=x_design))
            last = seq.frames_written - 1
            if at_end:
                effects.append(effect_entry(p_i, last, eff, model, ("after",), before=seq.read_frame(last)["x"],
                                            after=new.read_frame(last)["x"]))
        keyframes.append((ps.frame, x_in, x_design, x_out))
        seq = new
    t2 = time.perf_counter()
    images = render_keyframes(model, scene, rep, keyframes, root, width)
    if video:
        write_video(model, scene, rep, parent, seq, root / "before_after.mp4", width)
    if gallery is not None:
        write_gallery(images[-1], Path(gallery) / f"{name}.png")
    times["render_s"] = time.perf_counter() - t2
    summary = {"scene": name, "figure": rep.figure, "grid": grid, "dx": scene.dx, "frames": scene.frames,
               "edits": rows, "effects": effects, "images": [str(p) for p in images], "times": times}
    atomic_write_json(root / "summary.json", summary)
    for ef in effects:
        designed = f" (designed keyframe {ef['designed']:.4g})" if "designed" in ef else ""
        by_box = ""
        if "by_box" in ef:
            boxes = {t: "/".join(f"{v:.4g}" for v in ef["by_box"][t]) for t in ("before", "after")}
            by_box = f"; by box {boxes['before']} -> {boxes['after']}"
        short = f"; falls short in {shortfall_words(ef['falls_short'])}" if ef["falls_short"] else ""
        log(f"{name} pass {ef['pass']} (frame {ef['frame']}): {ef['measure']} {ef['before']:.4g} -> "
            f"{ef['after']:.4g}{designed}{by_box}{short}")
    return rows


#: what a finished pass leaves in its sequence folder: its input, its edits and its report
PASS_MARK = "reproduce_pass.json"
#: what a pass leaves once its edits are applied and its frames up to the keyframe written: the rest of
#: it is a simulation resumed from there, which an interrupted run resumes in turn
PASS_HEAD = "reproduce_head.json"


def run_pass(scene, seq, sub, keyframe: int, dest: Path, root: Path, log, progress: bool = False) -> tuple[dict, float]:
    """One pass's edits (all at ``keyframe``) applied in full to ``seq`` into ``dest``: (report, seconds);
    ``progress``: a line through ``log`` per frame written (:func:`frame_lines`).

    At the paper's grids a pass is hours, longer than a sitting: its edits, blend and guided
    re-simulation write the frames up to the keyframe (``edit_sequence``'s ``until``), then the frames
    after it are a resumed simulation: the frames of the edit applied in one go, bit for bit
    (tests/test_reproduce.py, tests/test_gui_simulating.py).
    A run that finds the first part done (:data:`PASS_HEAD`, same input and edits) resumes the second
    where it stopped; an interrupted first part is taken up at its last written frame
    (``edit_sequence``'s ``resume``). Edits that restore (splicing parent frames back after K) are
    applied whole in the first part."""
    from liquidctl.simulate import simulate
    from sim.sequence import Sequence, atomic_write_json

    from .edit import edit_sequence

    simulated, edited = frame_lines(log, seq.frames_written - 1) if progress else (None, None)
    key = _pass_key(seq, sub)                 # before the edit: it records its solutions in sub
    split = all(e.params.restore == 0 for e in sub.edits) and keyframe + 1 < seq.frames_written
    head = _started_pass(dest, key) if split else None
    if head is None:
        _remove_own(dest, root)
        t1 = time.perf_counter()
        report = edit_sequence(seq, sub, dest, "full", edited, require_success=True,
                               until=keyframe + 1 if split else None, resume=True)
        # an edit taken up from an interrupted run counts that run's time too (its total_ms)
        seconds = max(time.perf_counter() - t1, sum(r.get("total_ms", 0.0) for r in report["edits"]) / 1e3)
        head = dict(key, report=report, seconds=seconds)
        if split:
            atomic_write_json(dest / PASS_HEAD, head)
    else:
        log(f"resuming {dest} at frame {Sequence.open(dest).frames_written} (its edits were applied earlier "
            "on the same input)")
    report, seconds = head["report"], head["seconds"]
    if split:
        done = simulate(scene, dest, resume=True, progress=simulated)
        last = done.frames_written - 1
        # the resumed frames changed too; their seconds are in the manifest's stats
        for r in report["edits"]:
            if r.get("changed_frames") and r["changed_frames"][1] == keyframe:
                r["changed_frames"] = [r["changed_frames"][0], last]
        seconds += sum(float(st.get("seconds", 0.0)) for st in done.manifest["stats"][keyframe + 1:]
                       if isinstance(st, dict))
        atomic_write_json(dest / "report.json", report)
    atomic_write_json(dest / PASS_MARK, dict(key, report=report, seconds=seconds))
    return report, seconds


def _started_pass(dest: Path, key: dict) -> dict | None:
    """The :data:`PASS_HEAD` mark in ``dest`` of a pass begun from the same input and edits, else None."""
    from sim.sequence import Sequence, SequenceError

    try:
        head = json.loads((dest / PASS_HEAD).read_text())
        Sequence.open(dest)
    except (OSError, ValueError, SequenceError):
        return None
    key = json.loads(json.dumps(key))          # as it reads back from JSON
    if not isinstance(head, dict) or any(head.get(k) != v for k, v in key.items()) \
            or not {"report", "seconds"} <= set(head):
        return None
    return head


def _pass_key(seq, sub) -> dict:
    """What a pass's result depends on: its input sequence (its manifest, which records how and from
    what that sequence was made, so a re-simulated parent or a rerun pass differs) and its edits
    (as written, and the parameters they run with at this grid)."""
    import hashlib

    digest = hashlib.sha256((seq.path / "manifest.json").read_bytes()).hexdigest()
    return {"input": str(seq.path), "input_manifest_sha256": digest,
            "edits": [{"edit": e.to_json(), "params": e.params.as_dict()} for e in sub.edits]}


def finished_pass(dest: Path, seq, sub) -> dict | None:
    """The mark of a pass an earlier run finished in ``dest`` from the same input and edits, else None
    (a full pass at the paper's grid is an hour or more: an interrupted reproduction resumes at the
    first pass not finished)."""
    from sim.sequence import Sequence, SequenceError

    try:
        mark = json.loads((dest / PASS_MARK).read_text())
        Sequence.open(dest, require_complete=True)
    except (OSError, ValueError, SequenceError):
        return None
    if not isinstance(mark, dict):
        return None
    key = json.loads(json.dumps(_pass_key(seq, sub)))      # as it reads back from JSON
    if any(mark.get(k) != v for k, v in key.items()) or not {"report", "seconds"} <= set(mark):
        return None
    return mark


def _remove_own(dest: Path, root: Path) -> None:
    """A previous run's pass sequence (a sequence directory inside this reproduction's folder) is replaced."""
    if dest.exists():
        if dest.parent != root or not (dest / "manifest.json").is_file():
            raise InputError(f"{dest}: --out: exists and is not a sequence this command wrote; choose another --out")
        shutil.rmtree(dest)


def _patch_points(edits) -> np.ndarray:
    """The vertices (P, 3) m of the patch edits' meshes at their placements."""
    from .patches import read_mesh

    pts = []
    for e in edits:
        if e.kind == "patch":
            V, _ = read_mesh(e.mesh)
            T = np.asarray(e.transform, dtype=np.float64)
            pts.append(V @ T[:3, :3].T + T[:3, 3])
    return np.concatenate(pts) if pts else np.zeros((0, 3))


def designed_keyframe(model, x: np.ndarray, solved_session: Path) -> np.ndarray:
    """The pass's keyframe as the designer made it (Algorithm 1's post-warp, what the user sees while
    editing, Fig. 16–18's "deformed key frame"), replayed from the solutions the pass saved: (N, 3) m."""
    from .edit import apply_edit
    from .session import load_session

    xt = torch.from_numpy(np.ascontiguousarray(x))
    for i, e in enumerate(load_session(solved_session).edits):
        xt, _, _ = apply_edit(model, xt, e, i, str(solved_session))
    return xt.numpy()


def _drop_stale_parent(path: Path, root: Path, scene) -> None:
    """A parent this command simulated earlier from another version of the scene (another resolution or
    frame count) cannot be resumed: it is simulated afresh."""
    from sim.sequence import Sequence, SequenceError

    if not (path / "manifest.json").is_file():
        return
    try:
        m = Sequence.open(path).manifest
    except SequenceError:
        m = {}
    if m.get("scene") != scene.raw or m.get("grid_shape") != list(scene.shape):
        _remove_own(path, root)


def _downsampled(model, x: np.ndarray, open_cells: float) -> int:
    """Table 1's downsampled particles of a keyframe designed on the simulation's grid: its §6 preview set."""
    from .preprocess import downsample, preprocess

    xt = torch.from_numpy(np.ascontiguousarray(x))
    frame = preprocess(model, xt, open_cells)
    return int(downsample(model, xt, frame.phi, factor=2).shape[0])


# ----------------------------------------------------------------------------- images
ASPECT = 4 / 3        # every scene is drawn on a canvas of this shape


def camera(rep: Reproduction, width: int):
    """The scene's camera drawn on a ``width`` × width/ASPECT canvas: the same eye and direction, the
    field of view widened where needed so the session camera's whole view fits (one image size for all
    scenes: Open3D aborts at exit when a process has made offscreen renderers of several sizes)."""
    from .camera import Camera

    c = dict(rep.camera)
    aspect = c["width"] / c["height"]
    half = math.tan(math.radians(c["fov_deg"]) / 2)
    if aspect > ASPECT:                     # wider than the canvas: keep the horizontal field of view
        half *= aspect / ASPECT
    c["fov_deg"] = math.degrees(2 * math.atan(half))
    c["width"], c["height"] = int(width), max(16, int(round(width / ASPECT)))
    return Camera(**c)


def _frame_image(model, scene, cam, x: np.ndarray, k: int) -> np.ndarray:
    """Frame k's particles x (N, 3) m drawn as a surface, the moving solids at their pose of frame k."""
    from .surface import particle_phi

    from .render import FrameRenderer
    from .surface import solid_mesh

    posed = model.at(k / float(scene.fps))
    grid = model.grid
    r = FrameRenderer(3, grid.size, camera=cam, solid_mesh=solid_mesh(posed))
    try:
        phi = particle_phi(grid, x) if len(x) else None
        return r.render(x, phi=phi, dx=grid.dx)
    finally:
        r.close()


def render_keyframes(model, scene, rep, keyframes, root: Path, width: int) -> list[Path]:
    """Per pass K: ``keyframe_K_before.png`` (the input the user sketched on), ``keyframe_K_designed.png``
    (the deformed keyframe of Algorithm 1), ``keyframe_K_after.png`` (frame K of the re-simulated
    animation, what the guided simulation made of it) and ``before_after_K.png``, the three side by side."""
    from .images import write_png

    cam = camera(rep, width)
    out = []
    for k, *xs in keyframes:
        imgs = [_frame_image(model, scene, cam, x, k) for x in xs]
        for tag, img in zip(("before", "designed", "after"), imgs):
            write_png(root / f"keyframe_{k:06d}_{tag}.png", img)
        both = root / f"before_after_{k:06d}.png"
        write_png(both, np.concatenate(imgs, axis=1))
        out.append(both)
    return out


def write_video(model, scene, rep, parent, edited, path: Path, width: int) -> None:
    """The parent (left) and the edited animation (right), frame by frame, as an mp4."""
    from .images import write_mp4

    cam = camera(rep, width)

    def frames():
        for k in range(parent.frames_written):
            yield np.concatenate([_frame_image(model, scene, cam, s.read_frame(k)["x"], k)
                                  for s in (parent, edited)], axis=1)

    write_mp4(path, frames(), fps=float(scene.fps))


def write_gallery(image: Path, dest: Path, width: int = 480) -> None:
    """A small copy (``width`` pixels wide, both halves) of a before/after image for the README."""
    from PIL import Image

    dest.parent.mkdir(parents=True, exist_ok=True)
    with Image.open(image) as im:
        h = max(1, round(im.height * width / im.width))
        small = im.convert("RGB").resize((width, h), Image.LANCZOS)
        tmp = dest.with_name(f".{dest.name}.tmp")
        small.save(tmp, format="PNG", optimize=True)
        tmp.replace(dest)


# ----------------------------------------------------------------------------- the table
def format_table(rows: list[dict]) -> str:
    """Table 1's columns as text, one line per edit, with the paper's figures of the scene beside."""
    head = f"{'scene':11s} {'grid':12s} {'particles':>10s} {'downsampled':>11s} {'iter':>5s} {'opt ms':>9s} " \
           f"{'warp ms':>8s}   paper: grid, particles, downsampled, iter, opt, warp"
    lines = [head]
    for r in rows:
        p = PAPER_TABLE.get(r["scene"])
        paper = ""
        if p:
            fmt = lambda v, s: "NA" if v is None else s.format(v)   # noqa: E731
            paper = (f"{p[0]}, {fmt(p[1] and p[1] / 1e6, '{:.2f}M')}, {fmt(p[2] and p[2] / 1e3, '{:.1f}K')}, "
                     f"{p[3]}, {p[4]:.0f} ms, {p[5]:.0f} ms")
        lines.append(f"{r['scene']:11s} {r['grid']:12s} {r['particles']:>10d} {r['downsampled']:>11d} "
                     f"{r['iterations']:>5d} {r['opt_ms']:>9.0f} {r['warp_ms']:>8.0f}   {paper}")
    return "\n".join(lines)


def write_table(out: Path, rows: list[dict]) -> Path:
    from sim.sequence import atomic_write_json

    path = Path(out) / "table.json"
    atomic_write_json(path, {"columns": list(COLUMNS), "rows": rows,
                             "paper": {k: dict(zip(COLUMNS[1:], v)) for k, v in PAPER_TABLE.items()}})
    return path
