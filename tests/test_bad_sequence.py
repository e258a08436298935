"""Bad sequences (manifest and frames) through info, render and edit: exit 2 naming the file, input untouched."""
import io
import json
import shutil

import numpy as np
import pytest

from badinput import digest, refused, run, write_json
from liquidctl.simulate import simulate
from sim.scene import load_scene

DRAG = {"frame": 2, "kind": "drag", "from": [0.2, 0.3], "to": [0.22, 0.38], "params": {"window": 1}}


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    out = tmp_path_factory.mktemp("seq") / "tank"
    simulate(load_scene("tank2d").with_resolution(12).with_frames(5), out)
    return out


def frame(path):
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def save(path, **arrays):
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    path.write_bytes(buf.getvalue())


def nan_x(seq):
    f = frame(seq / "frames" / "000003.npz")
    f["x"][5] = np.nan
    save(seq / "frames" / "000003.npz", **f)
    return "frames/000003.npz", "x"


def nan_v(seq):
    f = frame(seq / "frames" / "000003.npz")
    f["v"][0, 1] = np.inf
    save(seq / "frames" / "000003.npz", **f)
    return "000003.npz", "v"


def fewer(seq):
    f = frame(seq / "frames" / "000002.npz")
    save(seq / "frames" / "000002.npz", x=f["x"][:-7], v=f["v"][:-7])
    return "000002.npz", "particles"


def far_f64(seq):
    f = frame(seq / "frames" / "000003.npz")
    save(seq / "frames" / "000003.npz", x=f["x"].astype(np.float64) + 1e6, v=f["v"])
    return "000003.npz", "x"


def far_f32(seq):
    f = frame(seq / "frames" / "000003.npz")
    f["x"][0] = [1e6, 0.5]
    save(seq / "frames" / "000003.npz", **f)
    return "000003.npz", "outside the domain"


def wrong_dim(seq):
    f = frame(seq / "frames" / "000001.npz")
    save(seq / "frames" / "000001.npz", x=np.zeros((len(f["x"]), 3), np.float32), v=f["v"])
    return "000001.npz", "x"


def no_v(seq):
    f = frame(seq / "frames" / "000001.npz")
    save(seq / "frames" / "000001.npz", x=f["x"])
    return "000001.npz", "v"


def dup_ids(seq):
    f = frame(seq / "frames" / "000001.npz")
    save(seq / "frames" / "000001.npz", x=f["x"], v=f["v"], id=np.zeros(len(f["x"]), np.int64))
    return "000001.npz", "id"


def torn(seq):
    (seq / "frames" / "000003.npz").write_bytes(b"PK\x03\x04 torn")
    return "000003.npz", "frame"


def missing_frame(seq):
    (seq / "frames" / "000002.npz").unlink()
    return "000002.npz", "missing"


def manifest(**change):
    def corrupt(seq):
        m = json.loads((seq / "manifest.json").read_text())
        for k, v in change.items():
            if v is KeyError:
                del m[k]
            else:
                m[k] = v
        write_json(seq / "manifest.json", m)
        return "manifest.json", next(iter(change))
    return corrupt


def not_json(seq):
    (seq / "manifest.json").write_text("{ not json")
    return "manifest.json", "manifest.json"


CASES = {
    "nan x": nan_x, "inf v": nan_v, "fewer particles": fewer, "float64 far away": far_f64, "far away": far_f32,
    "3 columns": wrong_dim, "no v": no_v, "duplicate ids": dup_ids, "torn": torn, "missing frame": missing_frame,
    "no grid_shape": manifest(grid_shape=KeyError), "no fps": manifest(fps=KeyError),
    "grid_shape negative": manifest(grid_shape=[-3, 0]), "grid_shape 3 of 2D": manifest(grid_shape=[12, 12, 12]),
    "grid_shape huge": manifest(grid_shape=[10 ** 9, 12]), "grid_shape string": manifest(grid_shape="12x12"),
    "grid_shape mismatch": manifest(grid_shape=[20, 20]), "dim": manifest(dim="two"), "dx": manifest(dx=-1),
    "fps": manifest(fps=None), "frames": manifest(frames="five"), "frames_written": manifest(frames_written=9),
    "complete": manifest(complete=False), "scene": manifest(scene="tank2d"), "stats": manifest(stats=3),
    "stats particles": manifest(stats=[{"particles": -4}]), "stats list": manifest(stats=[3, 4]), "format": manifest(format="other"),
    "version": manifest(version=7), "scene invalid": manifest(scene={"dim": 2}), "not json": not_json,
}


@pytest.fixture
def bad(good, tmp_path, request):
    seq = tmp_path / "bad"
    shutil.copytree(good, seq)
    return seq, CASES[request.param](seq)


@pytest.mark.parametrize("bad", sorted(CASES), indirect=True)
def test_info_refuses(bad, tmp_path):
    seq, (name, where) = bad
    before = digest(seq)
    rc, _, err = run("info", seq)
    if rc == 0:                                       # info reads only the last frame's content
        assert name.endswith(("000001.npz", "000002.npz", "000003.npz")), err
        rc, _, err = run("render", seq, "--out", tmp_path / "img", "--frames", "0:5", "--mode", "particles",
                         "--width", "320", "--height", "180")   # the suite's one pooled renderer size (test_render)
        assert not (tmp_path / "img").exists()
    refused(rc, err, name, where)
    assert digest(seq) == before


@pytest.mark.parametrize("bad", ["nan x", "inf v", "fewer particles", "float64 far away", "far away",
                                 "duplicate ids", "missing frame", "grid_shape mismatch"], indirect=True)
def test_edit_refuses_a_bad_frame_before_any_work(bad, tmp_path):
    seq, (name, where) = bad
    sess = write_json(tmp_path / "s.json", {"version": 1, "edits": [DRAG]})
    before = digest(seq, sess)
    rc, _, err = run("edit", seq, sess, "--out", tmp_path / "ed")
    refused(rc, err, name, where)
    assert digest(seq, sess) == before and not (tmp_path / "ed").exists()
    assert not list(tmp_path.glob(".ed.partial-*"))


def test_resume_refuses_a_bad_last_frame(good, tmp_path):
    seq = tmp_path / "part"
    shutil.copytree(good, seq)
    m = json.loads((seq / "manifest.json").read_text())
    m.update(frames=8, complete=False)
    m["scene"]["frames"] = 8
    write_json(seq / "manifest.json", m)
    nan_x_last = frame(seq / "frames" / "000004.npz")
    nan_x_last["x"][:] = np.nan
    save(seq / "frames" / "000004.npz", **nan_x_last)
    before = digest(seq)
    rc, _, err = run("simulate", "tank2d", "--resolution", "12", "--frames", "8", "--out", seq, "--resume")
    refused(rc, err, "000004.npz", "x")
    assert digest(seq) == before


def test_resume_from_a_frame_too_fast_to_follow_stops_in_one_line(good, tmp_path):
    """Finite velocities no frame's 1000 sub-steps can follow (3e5 m/s): the run stops before its
    first sub-step (exit 1, one line) instead of taking millions of them; the frames stay as they were."""
    seq = tmp_path / "part"
    shutil.copytree(good, seq)
    m = json.loads((seq / "manifest.json").read_text())
    m.update(frames=8, complete=False)
    m["scene"]["frames"] = 8
    write_json(seq / "manifest.json", m)
    f = frame(seq / "frames" / "000004.npz")
    f["v"][0] = [3e5, 0.0]
    save(seq / "frames" / "000004.npz", **f)
    before = digest(seq)
    rc, _, err = run("simulate", "tank2d", "--resolution", "12", "--frames", "8", "--out", seq, "--resume")
    assert rc == 1 and len(err.strip().splitlines()) == 1 and "sub-steps" in err and "Traceback" not in err, err
    assert digest(seq) == before
