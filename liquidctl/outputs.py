"""Output paths: checked before any work, built in a partial directory this program marks as its own.

An output (``--out``) is refused when it cannot be created, when it is of the
wrong kind (a file where a directory goes), or when it lies inside an input.
Work in progress goes to a hidden ``.NAME.partial-PID`` directory next to the
output holding a marker file; only directories with exactly that name *and*
that marker, whose process is gone, are ever removed as stale.
"""
from __future__ import annotations

import json
import os
import re
import shutil
from pathlib import Path

MARKER = ".liquidctl-partial"


class OutputError(ValueError):
    """An unusable output path: ``path``, ``fieldname`` (the flag) and what is wrong."""

    def __init__(self, path, fieldname: str, message: str):
        self.path, self.fieldname, self.message = str(path), fieldname, message
        super().__init__(f"{path}: {fieldname}: {message}")


def _inside(path: Path, root: Path) -> bool:
    return path == root or root in path.parents


def check_out(out, flag: str = "--out", *, directory: bool = True, inputs=()) -> Path:
    """Refuse an output that cannot be written: an existing file where a directory goes (or a directory
    where a file goes), a missing or unwritable ancestor, or a path inside (or equal to) an input."""
    out = Path(out)
    if out.exists():
        if directory and not out.is_dir():
            raise OutputError(out, flag, "exists and is a file, not a directory")
        if not directory and out.is_dir():
            raise OutputError(out, flag, "is a directory; give a file name")
    anc = out if out.is_dir() else out.parent      # an existing output file is replaced: its folder counts
    while not anc.exists() and anc != anc.parent:
        anc = anc.parent
    if not anc.is_dir():
        raise OutputError(out, flag, f"cannot be created: {anc} is a file, not a directory")
    if not os.access(anc, os.W_OK | os.X_OK):
        raise OutputError(out, flag, f"cannot be created: {anc} is not writable")
    real = out.resolve()
    for inp in inputs:
        inp = Path(inp).resolve()
        if _inside(real, inp):
            raise OutputError(out, flag, f"lies inside the input {inp}; an output never goes into its input")
    return out


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _stale(out) -> list[Path]:
    """``.NAME.partial-PID`` directories of ``out`` that this program left (marker file present) and whose
    process is gone."""
    out = Path(out)
    pattern = re.compile(r"\." + re.escape(out.name) + r"\.partial-(\d+)")
    found = []
    try:
        entries = list(os.scandir(out.parent))
    except OSError:
        return found
    for ent in entries:
        m = pattern.fullmatch(ent.name)
        if not m or not ent.is_dir(follow_symlinks=False):
            continue
        marker = Path(ent.path) / MARKER
        try:
            info = json.loads(marker.read_text())
        except (OSError, ValueError):
            continue                                  # not ours: leave it
        # the marker's process, and the name's (another until a run taking it up renames it), must be gone
        pids = {int(m.group(1)), info.get("pid") if isinstance(info, dict) else None}
        if None in pids or not all(isinstance(p, int) for p in pids) or any(_alive(p) for p in pids):
            continue
        found.append(Path(ent.path))
    return found


def clean_stale(out) -> list[Path]:
    """Remove ``.NAME.partial-PID`` directories of ``out`` that this program left (marker file present)
    and whose process is gone. Nothing else is touched, whatever characters NAME holds."""
    removed = _stale(out)
    for path in removed:
        shutil.rmtree(path, ignore_errors=True)
    return removed


def adopt_stale(out, accept) -> Path | None:
    """Take up the first stale partial directory of ``out`` (as :func:`clean_stale` finds them) for which
    ``accept(path)`` is true: renamed to this process's ``.NAME.partial-PID`` and marked as its own (an
    interrupted run taken up by a resumed one); the other stale ones are removed. None if none is taken."""
    out = Path(out)
    taken = None
    for path in sorted(_stale(out)):
        if taken is None and accept(path):
            taken = out.parent / f".{out.name}.partial-{os.getpid()}"
            if path != taken:
                shutil.rmtree(taken, ignore_errors=True)
                os.replace(path, taken)
            mark_partial(taken)
        elif path != taken:
            shutil.rmtree(path, ignore_errors=True)
    return taken


def make_partial(out) -> Path:
    """A fresh, marked ``.NAME.partial-PID`` directory next to ``out`` (stale ones removed first)."""
    out = Path(out)
    clean_stale(out)
    tmp = out.parent / f".{out.name}.partial-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    mark_partial(tmp)
    return tmp


def mark_partial(tmp) -> None:
    from sim.sequence import atomic_write_json

    atomic_write_json(Path(tmp) / MARKER, {"pid": os.getpid()})


def unmark(tmp) -> None:
    try:
        (Path(tmp) / MARKER).unlink()
    except FileNotFoundError:
        pass


def earlier_files(out, pattern: str, written) -> list[str]:
    """Names in the directory ``out`` matching ``pattern`` (a regular expression) that this run did not
    write (``written``): what an earlier render or export into the same folder left there. They are
    kept (a folder may be filled in chunks of frames, and nothing is deleted that this run did not
    make); the command says they are there."""
    out, written = Path(out), set(written)
    if not out.is_dir():
        return []
    rx = re.compile(pattern)
    return sorted(p.name for p in out.iterdir() if rx.fullmatch(p.name) and p.name not in written)


def earlier_note(out, names: list[str]) -> str | None:
    """The line that tells of :func:`earlier_files`, or None when there are none."""
    if not names:
        return None
    shown = ", ".join(names[:3]) + (", ..." if len(names) > 3 else "")
    return (f"note: {out} also holds {len(names)} file{'s' if len(names) != 1 else ''} from an earlier run "
            f"({shown}), left as they were")
