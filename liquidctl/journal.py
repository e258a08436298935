"""The journal that lets an interrupted edit run resume (``edit_sequence(..., resume=True)``).

At the paper's grids one edit's guided re-simulation is an hour or more, longer than a sitting. A
resumable run keeps, in its partial directory (:mod:`liquidctl.outputs`), ``journal.json``: the run's
key (input, edits, mode, ``until``), the edits finished so far (their reports and solutions, the frames
they replaced and the manifest's per-frame stats after them) and the edit being applied (its report and
solution once designed, its designed keyframe in ``design.npy``, and each frame it has written, with the
particle count and stats that frame records). Frames an edit writes go to ``pending/frames`` and move into
``frames/`` when the edit ends, so the frames it read from (an earlier edit's) are still there when a
later run takes up the edit where it stopped. A killed run leaves its partial directory; a later
resumable run of the same key adopts it (:func:`adopt`) and goes on from its last written frame, bit for
bit the frames of a run never interrupted (tests/test_journal.py).
"""
from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np

from sim.sequence import atomic_write_bytes, atomic_write_json, frame_name

JOURNAL = "journal.json"
PENDING = "pending"          # the edit being applied writes its frames to PENDING/frames
DESIGN = "design.npy"        # its designed keyframe (N, d) float32 m: a replayed θ need not give the same bits


def run_key(seq, session, mode: str, until: int | None) -> dict:
    """What a run's frames depend on, as it reads back from JSON: the input sequence (its path and
    manifest, which records how that sequence was made), the edits as given (with any stored solution)
    and the parameters they run with, the mode and ``until``."""
    digest = hashlib.sha256((seq.path / "manifest.json").read_bytes()).hexdigest()
    key = {"input": str(seq.path.resolve()), "input_manifest_sha256": digest, "mode": mode, "until": until,
           "edits": [{"edit": e.to_json(), "params": e.params.as_dict()} for e in session.edits]}
    return json.loads(json.dumps(key))


class Journal:
    """A resumable run's record in its partial directory ``tmp``; every change is saved at once (atomically).

    ``done``: per finished edit (in the order applied) ``report``, ``solution`` and ``resimulated`` (the
    edit_sequence's entry for it, or None); ``replaced``: the frames in ``frames/``; ``stats``: the
    manifest's per-frame stats after the last finished edit; ``current``: the edit being applied or None
    (``pos`` in the applying order; once designed ``report``, ``solution``, ``ms`` spent on it up to its
    last written frame; ``frames``: {frame: [particles, stats or None]} it wrote)."""

    def __init__(self, tmp: Path, data: dict):
        self.tmp, self.data = Path(tmp), data

    @classmethod
    def new(cls, tmp: Path, key: dict, stats: list) -> "Journal":
        j = cls(tmp, {"key": key, "done": [], "replaced": [], "stats": stats, "current": None})
        j.save()
        return j

    @classmethod
    def read(cls, tmp: Path, key: dict) -> "Journal | None":
        """The journal in ``tmp`` if it is one of a run with this ``key``, else None. A run killed after
        recording an edit as finished but before moving its frames into ``frames/`` has them moved now."""
        try:
            data = json.loads((Path(tmp) / JOURNAL).read_text())
        except (OSError, ValueError):
            return None
        if not isinstance(data, dict) or data.get("key") != key \
                or not {"done", "replaced", "stats", "current"} <= set(data):
            return None
        j = cls(tmp, data)
        if data["current"] is None:
            move_pending(Path(tmp))
        else:
            # a frame file written just before the kill, with no record yet, is written again
            src = Path(tmp) / PENDING / "frames"
            known = {frame_name(int(k)) for k in data["current"]["frames"]}
            for name in os.listdir(src) if src.is_dir() else []:
                if name not in known:
                    os.unlink(src / name)
        return j

    def save(self) -> None:
        atomic_write_json(self.tmp / JOURNAL, self.data)

    @property
    def done(self) -> list:
        return self.data["done"]

    def current(self, pos: int) -> dict | None:
        cur = self.data["current"]
        return cur if cur is not None and cur["pos"] == pos else None

    def begin(self, pos: int) -> None:
        """Edit ``pos`` (applying order) starts: the pending frames from here on are its own."""
        self.data["current"] = {"pos": pos, "frames": {}}
        self.save()

    def designed(self, report: dict, solution: dict, x_key: np.ndarray, ms: float) -> None:
        """The current edit's design: its report, solution and keyframe (N, d) float32 m, ``ms`` spent."""
        import io

        buf = io.BytesIO()
        np.save(buf, np.ascontiguousarray(x_key, dtype=np.float32))
        atomic_write_bytes(self.tmp / DESIGN, buf.getvalue())
        self.data["current"].update(report=report, solution=solution, ms=ms)
        self.save()

    def design(self) -> np.ndarray:
        return np.load(self.tmp / DESIGN)

    def wrote(self, k: int, particles: int, stats: dict | None, ms: float | None) -> None:
        """The current edit wrote frame k (its particle count and stats); ``ms`` spent on it so far."""
        cur = self.data["current"]
        cur["frames"][str(k)] = [particles, stats]
        if ms is not None and "ms" in cur:
            cur["ms"] = ms
        self.save()

    def written(self, k: int) -> tuple[int, dict | None] | None:
        """(particles, stats) of frame k as the current edit wrote it in an earlier run, else None."""
        cur = self.data["current"]
        got = None if cur is None else cur["frames"].get(str(k))
        return None if got is None else (int(got[0]), got[1])

    def finish(self, entry: dict, replaced, stats: list) -> None:
        """The current edit is finished (``entry``: its done record): recorded, then its frames moved."""
        self.done.append(entry)
        self.data.update(current=None, replaced=sorted(int(k) for k in replaced), stats=stats)
        self.save()
        move_pending(self.tmp)


def move_pending(tmp: Path) -> None:
    """The pending frames of the partial directory ``tmp`` moved into its ``frames/`` (an edit ended)."""
    src = Path(tmp) / PENDING / "frames"
    if src.is_dir():
        for name in sorted(os.listdir(src)):
            os.replace(src / name, Path(tmp) / "frames" / name)
