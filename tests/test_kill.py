"""Kill and interrupt: SIGKILL, SIGTERM and SIGINT during simulate, edit and render.

Each test waits on state the program reports (a frame or image file appearing), never on a fixed
sleep. SIGTERM/SIGINT: exit 143/130, no partial directory or temporary file left, inputs untouched;
SIGKILL: the input is intact, a resumed simulation is byte-exact and a later edit is not refused.
"""
import json
import os
import signal
import subprocess
import sys
import time

import pytest

from badinput import digest, run, write_json
from liquidctl.simulate import simulate
from sim.scene import load_scene
from sim.sequence import Sequence

DRAGS = [{"frame": 1 + i % 2, "kind": "drag", "from": [0.2 + 0.02 * (i % 5), 0.3], "to": [0.24 + 0.02 * (i % 5), 0.38]}
         for i in range(40)]


def start(*args):
    return subprocess.Popen([sys.executable, "-m", "liquidctl.cli", *map(str, args)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def wait_for(proc, condition, what, timeout=180):
    """Poll until ``condition()`` holds while ``proc`` still runs (its output is the state we wait on)."""
    t0 = time.monotonic()
    while not condition():
        if proc.poll() is not None:
            out, err = proc.communicate()
            pytest.fail(f"exited ({proc.returncode}) before {what}: {err}")
        if time.monotonic() - t0 > timeout:
            proc.kill()
            pytest.fail(f"timed out waiting for {what}")
        time.sleep(0.02)


def stop(proc, sig):
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=120)
    return proc.returncode, out, err


def leftovers(root):
    return sorted(str(p.relative_to(root)) for p in root.rglob("*")
                  if ".partial-" in p.name or p.name.endswith(".tmp") or (p.name.startswith(".") and ".mp4" in p.name))


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    out = tmp_path_factory.mktemp("k") / "tank"
    simulate(load_scene("tank2d").with_resolution(12).with_frames(3), out)
    return out


@pytest.fixture(scope="module")
def long(tmp_path_factory):
    out = tmp_path_factory.mktemp("k") / "long"
    simulate(load_scene("tank2d").with_resolution(12).with_frames(200), out)
    return out


def partial_frame(root, name):
    return lambda: any(root.glob(f".{name}.partial-*/frames/*.npz"))


@pytest.mark.parametrize("sig,code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_edit_interrupted_cleans_up(small, tmp_path, sig, code):
    sess = write_json(tmp_path / "s.json", {"version": 1, "edits": DRAGS})
    before = digest(small, sess)
    p = start("edit", small, sess, "--out", tmp_path / "ed", "--keyframe-only")
    wait_for(p, partial_frame(tmp_path, "ed"), "the first edited frame")
    rc, _, err = stop(p, sig)
    assert rc == code, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "ed").exists() and leftovers(tmp_path) == []
    assert digest(small, sess) == before
    one = write_json(tmp_path / "one.json", {"version": 1, "edits": DRAGS[:1]})
    rc, _, err = run("edit", small, one, "--out", tmp_path / "ed", "--keyframe-only")   # never refused afterwards
    assert rc == 0, err


def test_edit_killed_leaves_input_intact_and_is_not_in_the_way(small, tmp_path):
    sess = write_json(tmp_path / "s.json", {"version": 1, "edits": DRAGS})
    before = digest(small, sess)
    p = start("edit", small, sess, "--out", tmp_path / "ed", "--keyframe-only")
    wait_for(p, partial_frame(tmp_path, "ed"), "the first edited frame")
    rc, _, _ = stop(p, signal.SIGKILL)
    assert rc == -signal.SIGKILL
    assert digest(small, sess) == before and not (tmp_path / "ed").exists()
    assert len(list(tmp_path.glob(".ed.partial-*"))) == 1                  # what SIGKILL leaves ...
    one = write_json(tmp_path / "one.json", {"version": 1, "edits": DRAGS[:1]})
    rc, _, err = run("edit", small, one, "--out", tmp_path / "ed", "--keyframe-only")
    assert rc == 0, err
    assert leftovers(tmp_path) == []                                      # ... the next run removes
    Sequence.open(tmp_path / "ed", require_complete=True)


def journal_frames(root, name):
    """How many frames the edit being applied has recorded in a resumable run's journal (0 before)."""
    def count():
        for j in root.glob(f".{name}.partial-*/journal.json"):
            try:
                cur = json.loads(j.read_text())["current"]
            except (OSError, ValueError, KeyError):
                continue
            return len(cur["frames"]) if cur else 0
        return 0
    return count


def test_edit_resume_takes_up_a_terminated_full_edit_byte_exact(tmp_path):
    parent = tmp_path / "parent"
    simulate(load_scene("tank2d").with_resolution(16).with_frames(40), parent)
    sess = write_json(tmp_path / "s.json", {"version": 1, "edits": [
        {"frame": 30, "kind": "drag", "from": [0.3, 0.3], "to": [0.34, 0.4], "params": {"window": 20}}]})
    rc, _, err = run("edit", parent, sess, "--out", tmp_path / "whole")
    assert rc == 0, err
    p = start("edit", parent, sess, "--out", tmp_path / "ed", "--resume")
    wait_for(p, lambda: journal_frames(tmp_path, "ed")() >= 2, "two guided frames")
    rc, _, err = stop(p, signal.SIGTERM)
    assert rc == 143 and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "ed").exists() and len(list(tmp_path.glob(".ed.partial-*"))) == 1
    kept = journal_frames(tmp_path, "ed")()
    assert 2 <= kept < 20, "the window was done before the signal: the test proved nothing"
    rc, out, err = run("edit", parent, sess, "--out", tmp_path / "ed", "--resume")
    assert rc == 0, err
    assert leftovers(tmp_path) == []
    names = sorted(f.name for f in (tmp_path / "whole" / "frames").iterdir())
    assert names == sorted(f.name for f in (tmp_path / "ed" / "frames").iterdir())
    for name in names:
        assert (tmp_path / "ed" / "frames" / name).read_bytes() == (tmp_path / "whole" / "frames" / name).read_bytes()


def test_simulate_killed_resumes_byte_exact(tmp_path):
    scene = load_scene("dam2d").with_resolution(16).with_frames(40)
    simulate(scene, tmp_path / "full")
    p = start("simulate", "dam2d", "--resolution", "16", "--frames", "40", "--out", tmp_path / "part")
    wait_for(p, lambda: (tmp_path / "part" / "frames" / "000003.npz").exists(), "frame 3")
    rc, _, _ = stop(p, signal.SIGKILL)
    assert rc == -signal.SIGKILL
    m = json.loads((tmp_path / "part" / "manifest.json").read_text())
    assert not m["complete"], "finished before the kill: the test proved nothing"
    rc, _, err = run("simulate", "dam2d", "--resolution", "16", "--frames", "40", "--out", tmp_path / "part",
                     "--resume")
    assert rc == 0, err
    for i in range(40):
        name = f"frames/{i:06d}.npz"
        assert (tmp_path / "full" / name).read_bytes() == (tmp_path / "part" / name).read_bytes(), name
    assert leftovers(tmp_path) == []


@pytest.mark.parametrize("sig,code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_simulate_interrupted_exits_cleanly_and_resumes(tmp_path, sig, code):
    args = ["simulate", "tank2d", "--resolution", "12", "--frames", "2000", "--out", tmp_path / "seq"]
    p = start(*args)
    wait_for(p, lambda: (tmp_path / "seq" / "frames" / "000002.npz").exists(), "frame 2")
    rc, _, err = stop(p, sig)
    assert rc == code, err
    assert "Traceback" not in err and leftovers(tmp_path) == []
    seq = Sequence.open(tmp_path / "seq")
    n = seq.frames_written
    assert 2 <= n < 2000                                    # frame 2 may be on disk before the manifest counts it
    seq.read_frame(n - 1)                                   # whole frames only
    assert sorted(os.listdir(tmp_path / "seq" / "frames"))[-1] <= f"{n:06d}.npz"
    p = start(*args, "--resume")                           # a later run resumes it, and stops cleanly again
    wait_for(p, lambda: (tmp_path / "seq" / "frames" / f"{n + 1:06d}.npz").exists(), f"frame {n + 1}")
    rc, _, err = stop(p, sig)
    assert rc == code, err
    assert Sequence.open(tmp_path / "seq").frames_written > n and leftovers(tmp_path) == []


@pytest.mark.parametrize("sig,code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_render_interrupted_cleans_up(long, tmp_path, sig, code):
    before = digest(long)
    p = start("render", long, "--out", tmp_path / "img", "--mode", "particles", "--width", "64", "--height", "48")
    wait_for(p, lambda: any(tmp_path.glob(".img.partial-*/*.png")), "the first image")
    rc, _, err = stop(p, sig)
    assert rc == code, err
    assert not (tmp_path / "img").exists() and leftovers(tmp_path) == []
    assert digest(long) == before


def test_render_mp4_terminated_leaves_no_file(long, tmp_path):
    p = start("render", long, "--out", tmp_path / "a.mp4", "--mode", "particles", "--width", "64", "--height", "48")
    wait_for(p, lambda: any(tmp_path.glob(".a.mp4.*")), "the temporary video")
    rc, _, err = stop(p, signal.SIGTERM)
    assert rc == 143, err
    assert not (tmp_path / "a.mp4").exists() and leftovers(tmp_path) == []


def test_a_signal_inside_a_frames_zip_write_stays_the_signal(monkeypatch):
    """Ctrl-C landing inside numpy's zip writing came out as zipfile's ValueError from numpy's cleanup
    (exit 1 and a traceback, once in a fresh-clone run of the SIGINT test above): npz_bytes raises the
    signal's exception itself, and leaves other errors and the bytes as they are."""
    import io

    import numpy as np

    from sim import sequence

    x = np.arange(6, dtype=np.float32).reshape(3, 2)
    assert np.array_equal(np.load(io.BytesIO(sequence.npz_bytes(x=x)))["x"], x)

    def interrupted_savez(*args, **kwargs):                  # what numpy's savez does when the signal lands
        try:
            raise KeyboardInterrupt
        finally:
            raise ValueError("Can't close the ZIP file while there is an open writing handle on it.")

    monkeypatch.setattr(sequence.np, "savez", interrupted_savez)
    with pytest.raises(KeyboardInterrupt):
        sequence.npz_bytes(x=x)

    def broken_savez(*args, **kwargs):
        raise ValueError("a real error")

    monkeypatch.setattr(sequence.np, "savez", broken_savez)
    with pytest.raises(ValueError, match="a real error"):
        sequence.npz_bytes(x=x)
