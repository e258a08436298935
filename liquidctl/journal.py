"""The journal that lets an interrupted edit run resume (``edit_sequence(..., resume=True)``).

At the paper's grids one edit's guided re-simulation is an hour or more, longer than a sitting. A
resumable run keeps, in its partial directory (:mod:`liquidctl.outputs`), ``journal.json``: the run's
key (input, edits, mode, ``until``, torch's thread count), the edits finished so far (their reports and
solutions and the frames they wrote) and the edit being applied (its report and solution once designed,
its designed keyframe in ``design.npy``, and each frame it has written). A frame's record is its
particle count and its stats, as the manifest takes them (``Frames._record``), so the manifest's
per-frame stats are rebuilt from the records in the order written. Frames an edit writes go to
``pending/frames`` and move into ``frames/`` when the edit ends, so the frames it read from (an earlier
edit's) are still there when a later run takes up the edit where it stopped. A stopped run leaves its
partial directory; a later resumable run of the same key adopts it
(:func:`liquidctl.outputs.adopt_stale`, then :meth:`Journal.recover`) and goes on from its last
written frame, bit for bit the frames of a run never interrupted (tests/test_journal.py).
"""
from __future__ import annotations

import hashlib
import io
import json
import os
from pathlib import Path

import numpy as np
import torch

from sim.sequence import atomic_write_bytes, atomic_write_json, frame_name, remove_torn_temporaries

JOURNAL = "journal.json"
PENDING = "pending"          # the edit being applied writes its frames to PENDING/frames
DESIGN = "design.npy"        # its designed keyframe (N, d) float32 m: a replayed θ need not give the same bits


def run_key(seq, session, mode: str, until: int | None) -> dict:
    """What a run's frames depend on, as it reads back from JSON: the input sequence (its path and
    manifest, which records how that sequence was made), the edits as given (with any stored solution)
    and the parameters they run with, the mode, ``until``, and torch's CPU thread count (which orders
    its reductions, so another count need not give the same bits)."""
    digest = hashlib.sha256((seq.path / "manifest.json").read_bytes()).hexdigest()
    key = {"input": str(seq.path.resolve()), "input_manifest_sha256": digest, "mode": mode, "until": until,
           "threads": torch.get_num_threads(),
           "edits": [{"edit": e.to_json(), "params": e.params.as_dict()} for e in session.edits]}
    return json.loads(json.dumps(key))


class Journal:
    """A resumable run's record in its partial directory ``tmp``; every change is saved at once (atomically).

    ``done``: per finished edit (in the order applied) ``report``, ``solution``, ``resimulated`` (the
    edit_sequence's entry for it, or None) and ``frames``; ``current``: the edit being applied or None
    (``pos`` in the applying order, ``ms`` spent on it up to its last written frame, and once designed
    ``report`` and ``solution``). ``frames``: {frame: [particles, stats or None]} as written."""

    def __init__(self, tmp: Path, data: dict):
        self.tmp, self.data = Path(tmp), data

    @classmethod
    def new(cls, tmp: Path, key: dict) -> "Journal":
        j = cls(tmp, {"key": key, "done": [], "current": None})
        j.save()
        return j

    @classmethod
    def read(cls, tmp: Path, key: dict) -> "Journal | None":
        """The journal in ``tmp`` if it is one of a run with this ``key``, else None (reads only)."""
        try:
            data = json.loads((Path(tmp) / JOURNAL).read_text())
        except (OSError, ValueError):
            return None
        if not isinstance(data, dict) or data.get("key") != key or not {"done", "current"} <= set(data):
            return None
        return cls(tmp, data)

    def recover(self) -> None:
        """Tidy what a killed run left: the temporary files of its atomic writes, frames of an edit recorded
        as finished but not yet moved into ``frames/``, and a pending frame written just before the kill
        with no record yet (written again)."""
        pending = self.tmp / PENDING / "frames"
        # the directory is this run's now: any temporary in it is a dead run's
        remove_torn_temporaries([self.tmp, self.tmp / "frames", pending], names=".+")
        if self.current is None:
            move_pending(self.tmp)
            return
        known = {frame_name(int(k)) for k in self.current["frames"]}
        for name in os.listdir(pending) if pending.is_dir() else []:
            if name not in known:
                os.unlink(pending / name)

    def save(self) -> None:
        atomic_write_json(self.tmp / JOURNAL, self.data)

    @property
    def done(self) -> list:
        return self.data["done"]

    @property
    def current(self) -> dict | None:
        return self.data["current"]

    def begin(self, pos: int) -> None:
        """Edit ``pos`` (applying order) starts: the pending frames from here on are its own."""
        self.data["current"] = {"pos": pos, "ms": 0.0, "frames": {}}
        self.save()

    def designed(self, report: dict, solution: dict, x_key: np.ndarray, ms: float) -> None:
        """The current edit's design: its report, solution and keyframe (N, d) float32 m, ``ms`` spent."""
        buf = io.BytesIO()
        np.save(buf, np.ascontiguousarray(x_key, dtype=np.float32))
        atomic_write_bytes(self.tmp / DESIGN, buf.getvalue())
        self.current.update(report=report, solution=solution, ms=ms)
        self.save()

    def design(self) -> np.ndarray:
        return np.load(self.tmp / DESIGN)

    def wrote(self, k: int, particles: int, stats: dict | None, ms: float) -> None:
        """The current edit wrote frame k (its particle count and stats); ``ms`` spent on it so far."""
        self.current["frames"][str(k)] = [particles, stats]
        self.current["ms"] = ms
        self.save()

    def written(self, k: int) -> tuple[int, dict | None] | None:
        """(particles, stats) of frame k as the current edit wrote it in an earlier run, else None."""
        got = None if self.current is None else self.current["frames"].get(str(k))
        return None if got is None else (int(got[0]), got[1])

    def finish(self, entry: dict) -> None:
        """The current edit is finished (``entry``: its report, solution, resimulated): recorded with the
        frames it wrote, then those frames moved into ``frames/``."""
        self.done.append(dict(entry, frames=self.current["frames"]))
        self.data["current"] = None
        self.save()
        move_pending(self.tmp)


def move_pending(tmp: Path) -> None:
    """The pending frames of the partial directory ``tmp`` moved into its ``frames/`` (an edit ended)."""
    src = Path(tmp) / PENDING / "frames"
    if src.is_dir():
        for name in sorted(os.listdir(src)):
            os.replace(src / name, Path(tmp) / "frames" / name)
