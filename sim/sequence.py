"""Sequences on disk: ``manifest.json`` plus ``frames/NNNNNN.npz`` (see docs/formats.md).

Every file is written atomically (temporary file, then rename), so an
interrupted run never leaves a torn frame or manifest. A sequence is
``complete`` only once its last frame is written; until then it can be resumed.
"""
from __future__ import annotations

import contextlib
import glob
import io
import json
import math
import os
import tempfile
import zipfile
from pathlib import Path

import numpy as np

FORMAT = "liquidctl-sequence"
VERSION = 1


class SequenceError(ValueError):
    """Bad or unreadable sequence: ``path``, ``fieldname`` and what is wrong."""

    def __init__(self, path, fieldname: str, message: str):
        self.path, self.fieldname, self.message = str(path), fieldname, message
        super().__init__(f"{path}: {fieldname}: {message}")


def publish(tmp, path) -> None:
    """Move the finished temporary file ``tmp`` over ``path`` atomically, with the permissions a
    newly created file gets under the process's umask (mkstemp makes it 0600, which would keep
    the file from the rest of a render farm)."""
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    os.replace(tmp, path)


@contextlib.contextmanager
def atomic_file(path, suffix: str = ".tmp"):
    """Yield a temporary path next to ``path`` to write; when the block ends it is synced to disk and
    published over ``path`` (:func:`publish`), and on any failure or signal it is removed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # the process id in the name lets the clean-up find the file even when a signal lands between
    # mkstemp creating it and its name reaching this frame
    prefix = f".{path.name}.{os.getpid()}."
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=prefix, suffix=suffix)
        os.close(fd)
        yield tmp
        with open(tmp, "rb") as f:        # a renamed file must be on disk before it replaces the old one
            os.fsync(f.fileno())
        publish(tmp, path)
    except BaseException:
        for stray in path.parent.glob(glob.escape(prefix) + "*" + glob.escape(suffix)):
            stray.unlink(missing_ok=True)
        raise


def remove_torn_temporaries(dirs, names: str = r"\d{6}\.npz|manifest\.json") -> None:
    """The temporary files of atomic writes (:func:`atomic_file`'s ``.NAME.PID.XXXX.tmp``) of the files
    NAME matching ``names`` (a regular expression; by default a sequence's frames and manifest) that a
    killed run left in the directories ``dirs``."""
    import re

    pat = re.compile(r"\.(" + names + r")\.(\d+\.)?[A-Za-z0-9_]+\.tmp")
    for d in map(Path, dirs):
        for f in d.iterdir() if d.is_dir() else ():
            if pat.fullmatch(f.name) and f.is_file():
                f.unlink()


def atomic_write_bytes(path: Path, data: bytes) -> None:
    with atomic_file(path) as tmp, open(tmp, "wb") as f:
        f.write(data)


def atomic_write_json(path: Path, obj) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode())


def npz_bytes(**arrays) -> bytes:
    """The arrays as the bytes of an .npz file.

    A signal's exception (KeyboardInterrupt, the CLI's Terminated: BaseExceptions that are not
    Exceptions) raised while numpy writes into the zip archive is replaced by zipfile's "can't close
    the ZIP file while there is an open writing handle" from numpy's own cleanup, which turned Ctrl-C
    during a frame's write into exit 1 and a traceback; that exception is raised as it was."""
    buf = io.BytesIO()
    try:
        np.savez(buf, **arrays)
    except Exception as e:
        if isinstance(e.__context__, BaseException) and not isinstance(e.__context__, Exception):
            raise e.__context__ from None
        raise
    return buf.getvalue()


def frame_name(i: int) -> str:
    return f"{i:06d}.npz"


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def check_manifest(mpath, m: dict) -> None:
    """The manifest's fields, each of the type and range docs/formats.md gives (SequenceError otherwise)."""
    for key in ("dim", "grid_shape", "dx", "fps", "frames", "frames_written", "scene"):
        if key not in m:
            raise SequenceError(mpath, key, "missing")
    dim = m["dim"]
    if not _is_int(dim) or dim not in (2, 3):
        raise SequenceError(mpath, "dim", f"must be 2 or 3, got {dim!r}")
    gs = m["grid_shape"]
    if not isinstance(gs, list) or len(gs) != dim or not all(_is_int(c) and 2 <= c <= 1 << 16 for c in gs):
        raise SequenceError(mpath, "grid_shape", f"must be {dim} cell counts in 2..65536, got {gs!r}")
    for key in ("dx", "fps"):
        if not _is_num(m[key]) or m[key] <= 0:
            raise SequenceError(mpath, key, f"must be a positive number, got {m[key]!r}")
    if not _is_int(m["frames"]) or m["frames"] < 1:
        raise SequenceError(mpath, "frames", f"must be a positive integer, got {m['frames']!r}")
    fw = m["frames_written"]
    if not _is_int(fw) or not 0 <= fw <= m["frames"]:
        raise SequenceError(mpath, "frames_written", f"must be an integer in 0..{m['frames']}, got {fw!r}")
    if "complete" in m and (not isinstance(m["complete"], bool) or m["complete"] != (fw >= m["frames"])):
        raise SequenceError(mpath, "complete", f"{m['complete']!r} contradicts frames_written {fw} of {m['frames']}")
    if not isinstance(m["scene"], dict):
        raise SequenceError(mpath, "scene", "must be the scene table the sequence was simulated from")
    st = m.get("stats", [])
    if not isinstance(st, list) or not all(s is None or isinstance(s, dict) for s in st):
        raise SequenceError(mpath, "stats", "must be a list of per-frame objects")
    for i, s in enumerate(st):
        if s is not None and "particles" in s and not (_is_int(s["particles"]) and s["particles"] >= 0):
            raise SequenceError(mpath, f"stats[{i}].particles", f"must be a count, got {s['particles']!r}")


class Sequence:
    """A sequence directory. ``manifest`` is the parsed manifest.json."""

    def __init__(self, path, manifest: dict):
        self.path = Path(path)
        self.manifest = manifest
        self._count: int | None = None        # particle count of the frames (no ids, no stats)

    # -------------------------------------------------------------- creating
    @staticmethod
    def check_new(path) -> None:
        """Refuse a path that a new sequence would overwrite (an existing, non-empty directory)."""
        path = Path(path)
        if path.is_dir() and any(path.iterdir()):
            raise SequenceError(path, "out", "exists and is not empty (use --resume or another --out)")

    @classmethod
    def create(cls, path, manifest: dict) -> "Sequence":
        path = Path(path)
        cls.check_new(path)
        m = {"format": FORMAT, "version": VERSION, "frames_written": 0, "complete": False,
             "parent": None, "session": None, "stats": []}
        m.update(manifest)
        (path / "frames").mkdir(parents=True, exist_ok=True)
        seq = cls(path, m)
        seq.save_manifest()
        return seq

    def save_manifest(self) -> None:
        atomic_write_json(self.path / "manifest.json", self.manifest)

    def write_frame(self, i: int, x: np.ndarray, v: np.ndarray, **extra) -> None:
        """Write frame i (x, v: (N, d) float32) atomically."""
        data = npz_bytes(x=np.asarray(x, np.float32), v=np.asarray(v, np.float32), **extra)
        atomic_write_bytes(self.path / "frames" / frame_name(i), data)

    def finish_frame(self, i: int, stats: dict | None = None) -> None:
        """Record that frames 0..i are on disk (and the run's stats for frame i)."""
        self.manifest["frames_written"] = i + 1
        if stats is not None:
            st = self.manifest.setdefault("stats", [])
            del st[i:]
            st.append(stats)
        self.manifest["complete"] = self.manifest["frames_written"] >= self.manifest["frames"]
        self.save_manifest()

    # --------------------------------------------------------------- reading
    @classmethod
    def open(cls, path, require_complete: bool = False) -> "Sequence":
        path = Path(path)
        mpath = path / "manifest.json"
        if not path.exists():
            raise SequenceError(path, "path", "does not exist")
        if not path.is_dir():
            raise SequenceError(path, "path", "is not a sequence directory")
        if not mpath.is_file():
            raise SequenceError(path, "manifest.json", "missing (not a liquidctl sequence)")
        try:
            m = json.loads(mpath.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise SequenceError(path, "manifest.json", f"unreadable: {e}") from None
        if not isinstance(m, dict) or m.get("format") != FORMAT:
            raise SequenceError(mpath, "format", f"expected {FORMAT!r}")
        if m.get("version") != VERSION:
            raise SequenceError(mpath, "version", f"unsupported version {m.get('version')!r}")
        check_manifest(mpath, m)
        seq = cls(path, m)
        if require_complete and not m.get("complete"):
            raise SequenceError(mpath, "complete", f"sequence is incomplete ({m['frames_written']} of "
                                f"{m['frames']} frames); resume it with `liquidctl simulate --resume`")
        return seq

    @property
    def frames_written(self) -> int:
        return int(self.manifest["frames_written"])

    @property
    def dim(self) -> int:
        return int(self.manifest["dim"])

    def read_frame(self, i: int) -> dict:
        """Frame i as a dict of numpy arrays (at least ``x``, ``v``: (N, d) float32)."""
        if not 0 <= i < self.frames_written:
            raise SequenceError(self.path, "frame", f"{i} out of range 0..{self.frames_written - 1}")
        return self.read_frame_file(i)

    def read_frame_file(self, i: int) -> dict:
        """Frame i from its file, whether or not the manifest counts it yet (a sequence being written)."""
        fpath = self.path / "frames" / frame_name(i)
        if not fpath.is_file():
            raise SequenceError(fpath, "frame", "missing (the manifest counts it as written)")
        try:
            with np.load(fpath) as z:
                data = {k: z[k] for k in z.files}
        except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:
            raise SequenceError(fpath, "frame", f"unreadable: {e}") from None
        self.check_frame(fpath, i, data)
        return data

    def check_frame(self, fpath, i: int, data: dict) -> None:
        """Every frame read is checked: (N, d) float32 x and v, finite, inside the domain (within two
        cells), N the count the manifest records for it (or, without stats, that of the other frames),
        ``id`` (if any; sequences with sources or sinks) N unique int64, and ``next_id`` (if any) one
        integer above every id. Raises :class:`SequenceError` naming the file."""
        d, m = self.dim, self.manifest
        for key in ("x", "v"):
            a = data.get(key)
            if a is None or a.ndim != 2 or a.shape[1] != d:
                raise SequenceError(fpath, key, f"missing or not an (N, {d}) array")
            if a.dtype != np.float32:
                raise SequenceError(fpath, key, f"dtype {a.dtype}, expected float32")
            if not np.isfinite(a).all():
                bad = int((~np.isfinite(a)).any(axis=1).sum())
                raise SequenceError(fpath, key, f"{bad} of {a.shape[0]} particles have non-finite values")
        x = data["x"]
        if data["v"].shape != x.shape:
            raise SequenceError(fpath, "v", "shape differs from x")
        n = x.shape[0]
        if n:
            dx = float(m["dx"])
            size = np.asarray(m["grid_shape"], dtype=np.float64) * dx
            lo, hi = x.min(axis=0), x.max(axis=0)
            if (lo < -2 * dx).any() or (hi > size + 2 * dx).any():
                far = float(max((-lo).max(), (hi - size).max()))
                raise SequenceError(fpath, "x", f"particles lie {far:.3g} m outside the domain "
                                    f"[0, {[float(c) for c in size]}]")
        ids = data.get("id")
        if ids is not None:
            if ids.shape != (n,) or ids.dtype != np.int64:
                raise SequenceError(fpath, "id", f"must be {n} int64 (one per particle), got {ids.dtype} {ids.shape}")
            if len(np.unique(ids)) != n:
                raise SequenceError(fpath, "id", "particle ids are not unique")
        nxt = data.get("next_id")
        if nxt is not None:
            if ids is None or nxt.shape != () or nxt.dtype != np.int64 or (n and int(nxt) <= int(ids.max())):
                raise SequenceError(fpath, "next_id", "must be one int64 above every particle id (and only with id)")
        stats = m.get("stats") or []
        expected = stats[i].get("particles") if i < len(stats) and isinstance(stats[i], dict) else None
        if expected is None and ids is None:
            expected = self._count
        if expected is not None and n != expected:
            raise SequenceError(fpath, "x", f"{n} particles, but the sequence has {expected} in this frame")
        if ids is None and self._count is None:
            self._count = n

    def missing_frames(self) -> list[int]:
        """Frames 0..frames_written−1 whose file is absent."""
        have = set(os.listdir(self.path / "frames")) if (self.path / "frames").is_dir() else set()
        return [i for i in range(self.frames_written) if frame_name(i) not in have]
