"""Bad command-line flags: exit 2 and one line, never a traceback or a crashed renderer."""
import os
import subprocess
import sys

import pytest

from badinput import digest, refused, run
from liquidctl.simulate import simulate
from sim.scene import load_scene
from test_cli import cli


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    out = tmp_path_factory.mktemp("f") / "tank"
    simulate(load_scene("tank2d").with_resolution(12).with_frames(3), out)
    return out


SIMULATE = {
    "device unknown": (["--device", "gpu0"], "--device"),
    "device tpu": (["--device", "xla"], "--device"),
    "device cuda index": (["--device", "cuda:7"], "--device"),
    "frames 0": (["--frames", "0"], "--frames"),
    "frames negative": (["--frames", "-3"], "--frames"),
    "frames 1e9": (["--frames", "1000000000"], "frames"),
    "resolution 0": (["--resolution", "0"], "--resolution"),
    "resolution 3": (["--resolution", "3"], "resolution"),
    "resolution 512 3D": (["--resolution", "512"], "needs ~"),
}


def test_reproduce_progress_takes_no_value(tmp_path):
    rc, _, err = run("reproduce", "washer", "--progress=yes", "--out", tmp_path / "o")
    refused(rc, err, "--progress")
    assert not (tmp_path / "o").exists()


def test_edit_resume_takes_no_value(tmp_path):
    session = tmp_path / "s.json"
    session.write_text('{"version": 1, "edits": []}')
    rc, _, err = run("edit", tmp_path / "seq", session, "--out", tmp_path / "o", "--resume=yes")
    refused(rc, err, "--resume")
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("case", sorted(SIMULATE))
def test_bad_simulate_flags(tmp_path, case):
    flags, where = SIMULATE[case]
    scene = "dam3d" if "3D" in case else "tank2d"
    rc, _, err = run("simulate", scene, "--out", tmp_path / "o", *flags)
    refused(rc, err, where)
    assert not (tmp_path / "o").exists()


RENDER = {
    "step 0": (["--frames", "0:10:0"], "--frames"),
    "not a range": (["--frames", "abc"], "--frames"),
    "four parts": (["--frames", "1:2:3:4"], "--frames"),
    "no frame selected": (["--frames", "50"], "--frames"),
    "height 0": (["--height", "0"], "--height"),
    "width 9000": (["--width", "9000"], "--width"),
}


@pytest.mark.parametrize("case", sorted(RENDER))
def test_bad_render_flags(seq, tmp_path, case):
    flags, where = RENDER[case]
    before = digest(seq)
    rc, _, err = run("render", seq, "--out", tmp_path / "img", *flags)
    refused(rc, err, where)
    assert digest(seq) == before and not (tmp_path / "img").exists()


@pytest.mark.parametrize("size", [("0", "540"), ("-5", "540"), ("100000", "100000")])
def test_render_sizes_that_crashed_the_renderer(seq, tmp_path, size):
    """These aborted or segfaulted inside the renderer (exit 134/139): a real process, to see a crash."""
    rc, _, err = cli("render", seq, "--out", tmp_path / "a.png", "--width", size[0], "--height", size[1])
    refused(rc, err, "--width")
    assert not (tmp_path / "a.png").exists()


def test_info_into_a_closed_pipe(seq):
    """`liquidctl info SEQ | head -1`: the reader is gone; no BrokenPipeError traceback."""
    r, w = os.pipe()
    os.close(r)
    p = subprocess.run([sys.executable, "-m", "liquidctl.cli", "info", str(seq)], stdout=w,
                       stderr=subprocess.PIPE, text=True)
    os.close(w)
    assert p.returncode == 141 and p.stderr == "", p.stderr


@pytest.mark.parametrize("args", [["render", "SEQ", "--out", "o", "--width", "abc"], ["simulate", "tank2d"],
                                  ["render", "SEQ", "--out", "o", "--mode", "wireframe"], ["explode"]])
def test_usage_errors_are_one_line(seq, tmp_path, args):
    rc, _, err = run(*[seq if a == "SEQ" else tmp_path / a if a == "o" else a for a in args])
    refused(rc, err, "error")
    assert not (tmp_path / "o").exists()


def test_edit_flags(seq, tmp_path):
    rc, _, err = run("edit", seq, tmp_path / "s.json", "--out", tmp_path / "o", "--keyframe-only")
    refused(rc, err, "s.json")
    rc, _, err = run("edit", tmp_path / "nowhere", tmp_path / "s.json", "--out", tmp_path / "o")
    refused(rc, err, "nowhere")
