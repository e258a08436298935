"""Applying an edit session to a sequence (Algorithm 3), writing a new sequence.

The output is assembled in a hidden temporary directory next to ``out`` and
renamed into place only when complete, so an interrupted edit never leaves
a sequence that looks finished; the input is never modified.
"""
from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

import numpy as np
import torch

from sim.scene import parse_scene
from sim.sequence import Sequence, SequenceError, atomic_write_json, frame_name

from . import controls as ctl
from .keyframe import edit_keyframe
from .session import Edit, Session


def controls_for(edit: Edit, h: float) -> list[ctl.Control]:
    """World-space edit → control particles in cells."""
    if edit.kind == "stroke":
        return [ctl.stroke(torch.tensor(edit.points, dtype=torch.float64) / h, edit.target)]
    if edit.kind == "drag":
        return [ctl.drag(torch.tensor(edit.source, dtype=torch.float64) / h,
                         torch.tensor(edit.dest, dtype=torch.float64) / h)]
    raise ValueError(f"unsupported edit kind {edit.kind!r}")


def sequence_model(seq: Sequence):
    scene = parse_scene(seq.manifest["scene"], str(seq.path / "manifest.json"))
    if list(scene.shape) != list(seq.manifest["grid_shape"]):
        raise SequenceError(seq.path / "manifest.json", "grid_shape", "does not match its scene")
    return scene, scene.model()


def apply_edit(model, x: torch.Tensor, edit: Edit):
    """One edit on frame particles x (N, d) m → (new x, report dict, solution dict or None)."""
    h = model.grid.dx
    theta = None
    if edit.solution is not None:
        theta = torch.tensor(edit.solution["theta"], dtype=torch.float64)
    res = edit_keyframe(model, x, controls_for(edit, h), edit.params, theta=theta)
    rep = res.report
    if theta is None:
        ok = (torch.isfinite(res.x).all() and rep["objective_after"] < rep["objective_before"] * (1 - 1e-6))
        if not ok:
            rep["status"] = "failed: the solve did not reduce the objective; keyframe left unedited"
            return x, rep, None
        solution = {"theta": res.theta.tolist(), "report": {k: rep[k] for k in
                    ("iterations", "objective_before", "objective_after", "gradient_norm", "status")}}
    else:
        solution = edit.solution
    return res.x, rep, solution


def _link_or_copy(src: Path, dst: Path) -> None:
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def edit_sequence(seq: Sequence, session: Session, out: Path, keyframe_only: bool = True, progress=None) -> dict:
    """Apply ``session`` to ``seq`` into the new sequence ``out``; returns the report."""
    out = Path(out)
    if out.exists():
        raise SequenceError(out, "out", "exists (an edit never overwrites; choose a new --out)")
    if not keyframe_only:
        raise SequenceError(out, "mode", "propagating edits and re-simulating (§5) is not built yet; use --keyframe-only")
    scene, model = sequence_model(seq)
    order = sorted(range(len(session.edits)), key=lambda i: session.edits[i].frame)
    tmp = out.parent / f".{out.name}.partial-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    manifest = dict(seq.manifest)
    manifest.update(parent=str(seq.path.resolve()), session="session.json", complete=False, frames_written=0)
    new = Sequence.create(tmp, manifest)
    reports = [None] * len(session.edits)
    try:
        edited = {}
        for i in order:
            e = session.edits[i]
            x = edited.get(e.frame)
            if x is None:
                x = torch.from_numpy(np.ascontiguousarray(seq.read_frame(e.frame)["x"]))
            t0 = time.perf_counter()
            x, rep, sol = apply_edit(model, x, e)
            rep = dict(rep, edit=i, frame=e.frame, kind=e.kind, total_ms=(time.perf_counter() - t0) * 1e3)
            reports[i] = rep
            if sol is not None:
                e.solution = sol
            edited[e.frame] = x
            if progress:
                progress(i, rep)
        for k in range(seq.frames_written):
            src = seq.path / "frames" / frame_name(k)
            if k in edited:
                f = seq.read_frame(k)
                new.write_frame(k, edited[k].numpy(), f["v"])
            else:
                seq.read_frame(k)          # refuse to propagate a torn parent frame
                _link_or_copy(src, tmp / "frames" / frame_name(k))
        session.save(tmp / "session.json")
        report = {"edits": reports}
        atomic_write_json(tmp / "report.json", report)
        new.manifest["stats"] = seq.manifest.get("stats", [])
        new.finish_frame(seq.frames_written - 1)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return report
