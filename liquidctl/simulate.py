"""Running a scene into a sequence on disk, resumable frame by frame."""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from sim.flip import State, advance_to, frame_stats
from sim.scene import Scene, parse_scene, seed_particles
from sim.sequence import Sequence, SequenceError, remove_torn_temporaries


def scene_manifest(scene: Scene, device: str) -> dict:
    return {"dim": scene.dim, "grid_shape": list(scene.shape), "dx": scene.dx, "origin": [0.0] * scene.dim,
            "fps": scene.fps, "frames": scene.frames, "scene": scene.raw, "scene_name": scene.name,
            "device": device}


def sequence_model(seq: Sequence):
    """The scene a sequence was made from (its manifest's table) and its model; SequenceError if the
    scene's grid is not the sequence's."""
    scene = parse_scene(seq.manifest["scene"], str(seq.path / "manifest.json"))
    if list(scene.shape) != list(seq.manifest["grid_shape"]):
        raise SequenceError(seq.path / "manifest.json", "grid_shape", "does not match its scene")
    return scene, scene.model()


def scene_difference(a: dict, b: dict) -> str:
    """The first top-level field where scene tables ``a`` (on disk) and ``b`` (asked for) differ, in words."""
    for k in sorted(set(a) | set(b)):
        if a.get(k) != b.get(k):
            return f"{k}: the sequence has {a.get(k, 'none')!r}, this run asks for {b.get(k, 'none')!r}"
    return "grid shape differs"


def check_resume(scene: Scene, out: Path) -> Sequence:
    """The sequence at ``out`` if ``scene`` may resume it (the same scene and grid, at least the frames
    written); raises SequenceError naming what differs."""
    seq = Sequence.open(out)
    m = seq.manifest
    if _without_frames(m["scene"]) != _without_frames(scene.raw) or m["grid_shape"] != list(scene.shape):
        raise SequenceError(out, "scene", "the sequence was made from a different scene; cannot resume it "
                                          f"({scene_difference(m['scene'], scene.raw)})")
    start = seq.frames_written
    if scene.frames < start:
        raise SequenceError(out, "frames", f"the sequence has {start} frames written; {scene.frames} "
                                           f"frames would drop the last {start - scene.frames} (nothing changed; "
                                           "simulate a shorter run into a new --out)")
    return seq


def simulate(scene: Scene, out: Path, device: str = "cpu", resume: bool = False, progress=None) -> Sequence:
    """Simulate ``scene.frames`` frames (frame 0 is the seeded initial state) into ``out``.

    With ``resume`` an existing, incomplete sequence of the same scene
    continues from its last written frame; the frames are identical to those
    of an uninterrupted run. A scene that differs only in ``frames`` sets the
    sequence's length: more frames extend a finished run (the frames on disk
    stay, the new ones are those an uninterrupted longer run makes), fewer
    than are written are refused. ``progress(i, stats)`` is called per frame.
    """
    out = Path(out)
    model = scene.model(device)
    if resume and (out / "manifest.json").exists():
        remove_torn_temporaries([out, out / "frames"])
        seq = check_resume(scene, out)
        m = seq.manifest
        start = seq.frames_written
        if start == 0:
            state = seed_particles(scene, device)
        else:
            state = state_from_frame(seq.read_frame(start - 1), (start - 1) / scene.fps, device)
            if scene.has_ids and state.id is None:
                raise SequenceError(out, "id", "the scene has sources or sinks but the sequence's frames carry "
                                               "no particle ids; cannot resume it")
        if scene.frames != m["frames"]:          # only once the resume is known to go ahead
            m.update(frames=scene.frames, scene=scene.raw, complete=start >= scene.frames)
            seq.save_manifest()
    else:
        seq = Sequence.create(out, scene_manifest(scene, device))
        start = 0
        state = seed_particles(scene, device)
    for i in range(start, scene.frames):
        t0 = time.perf_counter()
        infos = []
        if i > 0:
            state, infos = advance_to(state, model, i / scene.fps)
        seq.write_frame(i, state.x.cpu().numpy(), state.v.cpu().numpy(), **id_arrays(state))
        stats = frame_stats(infos, time.perf_counter() - t0, int(state.x.shape[0]))
        seq.finish_frame(i, stats)
        if progress is not None:
            progress(i, stats)
    return seq


def _without_frames(raw: dict) -> dict:
    return {k: v for k, v in raw.items() if k != "frames"}


def id_arrays(state: State) -> dict:
    """The frame arrays of a state's particle ids: ``id`` (N,) and ``next_id`` () int64, or none."""
    if state.id is None:
        return {}
    return {"id": state.id.cpu().numpy().astype(np.int64), "next_id": np.int64(state.next_id)}


def state_from_frame(f: dict, t: float, device="cpu") -> State:
    """A frame's arrays (``x``, ``v``, and ``id``/``next_id`` if present) → a :class:`State` at time t (s)."""
    x = torch.from_numpy(np.ascontiguousarray(f["x"])).to(device)
    v = torch.from_numpy(np.ascontiguousarray(f["v"])).to(device)
    if "id" not in f:
        return State(x, v, t)
    ids = torch.from_numpy(np.ascontiguousarray(f["id"])).to(device)
    # a frame written without next_id (another tool's): the ids it holds are the ones known to be given
    nxt = int(f["next_id"]) if "next_id" in f else (int(ids.max()) + 1 if ids.numel() else 0)
    return State(x, v, t, ids, nxt)


def frame_state(seq: Sequence, i: int, device="cpu") -> State:
    return state_from_frame(seq.read_frame(i), i / float(seq.manifest["fps"]), device)
