"""``liquidctl edit --keyframe-only`` end to end: sessions, reports, replay, bad input."""
import hashlib
import json

import numpy as np
import pytest

from liquidctl.simulate import simulate
from sim.scene import load_scene
from sim.sequence import Sequence
from test_cli import cli

STROKE = {"frame": 2, "kind": "stroke", "target": "free_surface",
          "points": [[0.35, 0.41], [0.42, 0.5], [0.5, 0.55], [0.58, 0.5], [0.65, 0.41]]}
DRAG = {"frame": 1, "kind": "drag", "from": [0.2, 0.38], "to": [0.22, 0.46]}


@pytest.fixture(scope="module")
def tank_seq(tmp_path_factory):
    out = tmp_path_factory.mktemp("seq") / "tank"
    simulate(load_scene("tank2d").with_frames(4), out)
    return out


def digest(path):
    h = hashlib.sha256()
    for f in sorted(path.rglob("*")):
        if f.is_file():
            h.update(f.name.encode() + f.read_bytes())
    return h.hexdigest()


def write(tmp_path, obj, name="session.json"):
    p = tmp_path / name
    p.write_text(json.dumps(obj) if not isinstance(obj, str) else obj)
    return p


def test_edit_writes_new_sequence_report_and_replays_identically(tank_seq, tmp_path):
    before = digest(tank_seq)
    sess = write(tmp_path, {"version": 1, "edits": [DRAG, STROKE]})
    rc, out, err = cli("edit", tank_seq, sess, "--out", tmp_path / "ed", "--keyframe-only")
    assert rc == 0, err
    assert digest(tank_seq) == before                                   # the input is untouched
    ed = Sequence.open(tmp_path / "ed", require_complete=True)
    assert ed.manifest["parent"] == str(tank_seq.resolve()) and ed.manifest["session"] == "session.json"
    report = json.loads((tmp_path / "ed" / "report.json").read_text())["edits"]
    for r in report:
        for key in ("iterations", "objective_before", "objective_after", "gradient_norm", "solve_ms",
                    "warp_ms", "volume_change", "max_displacement"):
            assert key in r
        assert r["objective_after"] < r["objective_before"]
    parent = Sequence.open(tank_seq)
    for k in (0, 3):                                                    # unedited frames are the parent's
        assert (tmp_path / "ed" / "frames" / f"{k:06d}.npz").read_bytes() == \
               (tank_seq / "frames" / f"{k:06d}.npz").read_bytes()
    for k in (1, 2):                                                    # same particles, same order, moved
        a, b = parent.read_frame(k)["x"], ed.read_frame(k)["x"]
        assert a.shape == b.shape and np.abs(a - b).max() > 0.02
    saved = json.loads((tmp_path / "ed" / "session.json").read_text())
    assert all("theta" in e["solution"] for e in saved["edits"])
    rc, out, err = cli("edit", tank_seq, tmp_path / "ed" / "session.json", "--out", tmp_path / "re", "--keyframe-only")
    assert rc == 0 and "replayed from its stored solution" in out and "0 iterations" not in out, err
    for k in range(4):
        assert (tmp_path / "ed" / "frames" / f"{k:06d}.npz").read_bytes() == \
               (tmp_path / "re" / "frames" / f"{k:06d}.npz").read_bytes()
    rc, _, err = cli("edit", tank_seq, sess, "--out", tmp_path / "ed", "--keyframe-only")
    assert rc == 2 and "exists" in err                                  # never overwrites


BAD = {
    "empty stroke": ({**STROKE, "points": []}, "edits[0].points"),
    "single point": ({**STROKE, "points": [[0.5, 0.5]]}, "edits[0].points"),
    "outside": ({**STROKE, "points": [[0.5, 0.5], [1.5, 0.5]]}, "edits[0].points[1]"),
    "nan": ('{"version": 1, "edits": [{"frame": 1, "kind": "drag", "from": [NaN, 0.3], "to": [0.2, 0.4]}]}', "edits[0].from"),
    "target": ({**STROKE, "target": "surface"}, "edits[0].target"),
    "kind": ({**STROKE, "kind": "sculpt"}, "edits[0].kind"),
    "frame": ({**STROKE, "frame": 9}, "edits[0].frame"),
    "weight": ({**STROKE, "params": {"f0": -1}}, "edits[0].params.f0"),
    "w_r": ({**STROKE, "params": {"w_r": -0.5}}, "edits[0].params.w_r"),
    "n_a": ({**STROKE, "params": {"n_a": 0}}, "edits[0].params.n_a"),
    "json": ("{\"version\": 1, \"edits\": [", "json"),
    "2D width": ({**STROKE, "params": {"width": 6}}, "edits[0].params.width"),
    "2D depth_alpha": ({**STROKE, "params": {"depth_alpha": 2}}, "edits[0].params.depth_alpha"),
    "open_cells": ({**STROKE, "params": {"open_cells": -1}}, "edits[0].params.open_cells"),
    "plateau": ({**STROKE, "params": {"plateau": -0.1}}, "edits[0].params.plateau"),
    "restore negative": ({**STROKE, "params": {"restore": -1}}, "edits[0].params.restore"),
    "restore fraction": ({**STROKE, "params": {"restore": 2.5}}, "edits[0].params.restore"),
    "restore huge": ({**STROKE, "params": {"restore": 10 ** 7}}, "edits[0].params.restore"),
    "restore text": ({**STROKE, "params": {"restore": "5"}}, "edits[0].params.restore"),
    "restore_tol zero": ({**STROKE, "params": {"restore": 3, "restore_tol": 0}}, "edits[0].params.restore_tol"),
    "restore_tol nan": ({**STROKE, "params": {"restore_tol": float("nan")}}, "edits[0].params.restore_tol"),
    # 0.55 m (17 cells) above the water: out of every basis' reach, as a screen stroke's rays would be
    "stroke in the air": ({**STROKE, "points": [[0.3, 0.95], [0.5, 0.97]]}, "edits[0].points"),
    "misspelt version": ('{"verison": 1, "edits": [{"frame": 1, "kind": "drag", "from": [0.2, 0.38], '
                         '"to": [0.22, 0.46]}]}', "verison"),
}


def test_a_misspelt_parameter_lists_those_the_edit_takes(tank_seq, tmp_path):
    sess = write(tmp_path, {"version": 1, "edits": [{**STROKE, "params": {"open_cell": 1}}]})
    rc, _, err = cli("edit", tank_seq, sess, "--out", tmp_path / "o", "--keyframe-only")
    assert rc == 2 and "edits[0].params.open_cell: unknown parameter" in err and "open_cells" in err, err
    assert "radius" not in err                                        # a velocity edit's, refused on a stroke


def test_an_opening_that_takes_all_the_liquid_says_what_to_change(tank_seq, tmp_path):
    """On an 8-cell design grid the default opening (3 of its cells) removes the tank's 0.4 m of water: the
    edit fails saying so and naming both parameters that bring the liquid back, and the others go on."""
    sess = write(tmp_path, {"version": 1, "edits": [{**STROKE, "params": {"design_resolution": 8}}, DRAG]})
    rc, out, err = cli("edit", tank_seq, sess, "--out", tmp_path / "o", "--keyframe-only")
    assert rc == 0 and "1 failed: edits[0]" in out, err
    line = next(ln for ln in out.splitlines() if ln.startswith("edit 0 "))
    assert "has no free_surface to edit" in line and "removes all its liquid" in line and "8-cell design grid" in line
    assert "lower params.open_cells or raise params.design_resolution" in line
    sess = write(tmp_path, {"version": 1, "edits": [{**STROKE, "params": {"open_cells": 32}}]})
    rc, _, err = cli("edit", tank_seq, sess, "--out", tmp_path / "o2", "--keyframe-only")
    assert rc == 2 and "every edit failed" in err and "params.open_cells = 32 cells removes all" in err, err
    sess = write(tmp_path, {"version": 1, "edits": [{**STROKE, "params": {"design_resolution": 16}}]})
    rc, _, err = cli("edit", tank_seq, sess, "--out", tmp_path / "o3", "--keyframe-only")
    assert rc == 0, err                                                  # twice the cells: the water is back


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_session_exits_2_naming_edit_and_field(tank_seq, tmp_path, case):
    edit, where = BAD[case]
    obj = edit if isinstance(edit, str) else {"version": 1, "edits": [edit]}
    sess = write(tmp_path, obj)
    rc, _, err = cli("edit", tank_seq, sess, "--out", tmp_path / "o", "--keyframe-only")
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and where in lines[0] and str(sess) in lines[0], err
    assert not (tmp_path / "o").exists()


def test_points_inside_a_solid_are_rejected(tmp_path):
    scene = tmp_path / "s.toml"
    scene.write_text("dim = 2\nsize = [1.0, 1.0]\nresolution = 16\nfps = 30\nframes = 2\n"
                     "[[liquid]]\nbox = { min = [0.0, 0.0], max = [1.0, 0.4] }\n"
                     "[[solid]]\nbox = { min = [0.4, 0.5], max = [0.6, 0.7] }\n")
    rc, _, err = cli("simulate", scene, "--out", tmp_path / "seq")
    assert rc == 0, err
    sess = write(tmp_path, {"version": 1, "edits": [{**STROKE, "frame": 1, "points": [[0.3, 0.6], [0.5, 0.6]]}]})
    rc, _, err = cli("edit", tmp_path / "seq", sess, "--out", tmp_path / "o", "--keyframe-only")
    assert rc == 2 and "edits[0].points[1]" in err and "inside a solid" in err


def test_failed_solve_is_reported_and_frame_left_alone(tmp_path):
    out = tmp_path / "shallow"
    scene = tmp_path / "s.toml"
    scene.write_text("dim = 2\nsize = [1.0, 1.0]\nresolution = 16\nfps = 30\nframes = 2\n"
                     "[[liquid]]\nbox = { min = [0.0, 0.0], max = [1.0, 0.07] }\n")
    assert cli("simulate", scene, "--out", out)[0] == 0
    # a liquid layer one cell deep has no medial particles: nothing for a medial stroke to pull
    sess = write(tmp_path, {"version": 1, "edits": [{"frame": 1, "kind": "stroke", "target": "medial",
                                                     "points": [[0.3, 0.5], [0.7, 0.5]]}]})
    rc, stdout, err = cli("edit", out, sess, "--out", tmp_path / "o", "--keyframe-only")
    assert rc == 2 and "edits[0]" in err and "every edit failed" in err, err     # nothing succeeded: nothing written
    assert "has no medial to edit" in err                                          # and why
    assert not (tmp_path / "o").exists()
    sess = write(tmp_path, {"version": 1, "edits": [
        {"frame": 1, "kind": "stroke", "target": "medial", "points": [[0.3, 0.5], [0.7, 0.5]]},
        {"frame": 0, "kind": "drag", "from": [0.5, 0.03], "to": [0.52, 0.06]}]})
    rc, stdout, err = cli("edit", out, sess, "--out", tmp_path / "o", "--keyframe-only")
    assert rc == 0 and "1 failed: edits[0]" in stdout, err
    reps = json.loads((tmp_path / "o" / "report.json").read_text())["edits"]
    assert [r["edit"] for r in reps] == [1, 0]                                  # applied in frame order
    assert reps[1]["status"].startswith("failed") and not reps[0]["status"].startswith("failed")
    assert (tmp_path / "o" / "frames" / "000001.npz").read_bytes() == (out / "frames" / "000001.npz").read_bytes()


@pytest.fixture(scope="module")
def tank3d_seq(tmp_path_factory):
    out = tmp_path_factory.mktemp("seq3") / "tank3d"
    simulate(load_scene("tank3d").with_resolution(20).with_frames(2), out)
    return out


CAMERA = {"eye": [0.5, 0.9, 2.4], "target": [0.5, 0.4, 0.5], "up": [0.0, 1.0, 0.0], "fov_deg": 40.0,
          "width": 320, "height": 240}


def pixels_of(points):
    from liquidctl.camera import Camera, project
    return project(Camera(**CAMERA), np.array(points, dtype=np.float64)).tolist()


def test_screen_stroke_drag_and_patch_edits(tank3d_seq, tmp_path):
    stroke_px = pixels_of([[0.3, 0.47, 0.6], [0.4, 0.55, 0.6], [0.5, 0.58, 0.6], [0.6, 0.55, 0.6], [0.7, 0.47, 0.6]])
    drag_px = pixels_of([[0.25, 0.4, 0.9], [0.25, 0.5, 0.9]])
    # a small square patch (two triangles, remeshed to the grid spacing) just above the surface
    (tmp_path / "patch.obj").write_text("v 0.35 0.47 0.35\nv 0.65 0.47 0.35\nv 0.65 0.47 0.65\nv 0.35 0.47 0.65\n"
                                        "f 1 2 3\nf 1 3 4\n")
    edits = [{"frame": 1, "kind": "stroke", "target": "free_surface", "pixels": stroke_px, "camera": CAMERA},
             {"frame": 1, "kind": "drag", "camera": CAMERA, "from": drag_px[0], "to": drag_px[1]},
             {"frame": 1, "kind": "patch", "mesh": "patch.obj"}]
    sess = write(tmp_path, {"version": 1, "edits": edits})
    rc, out, err = cli("edit", tank3d_seq, sess, "--out", tmp_path / "ed", "--keyframe-only")
    assert rc == 0, err
    report = json.loads((tmp_path / "ed" / "report.json").read_text())["edits"]
    assert [r["kind"] for r in report] == ["stroke", "drag", "patch"]
    assert all(r["objective_after"] < r["objective_before"] for r in report), report
    a = Sequence.open(tank3d_seq).read_frame(1)["x"]
    b = Sequence.open(tmp_path / "ed").read_frame(1)["x"]
    assert a.shape == b.shape and np.abs(a - b).max() > 0.05
    rc, _, err = cli("edit", tank3d_seq, tmp_path / "ed" / "session.json", "--out", tmp_path / "re", "--keyframe-only")
    assert rc == 0, err
    assert (tmp_path / "ed" / "frames" / "000001.npz").read_bytes() == (tmp_path / "re" / "frames" / "000001.npz").read_bytes()


BAD_3D = {
    "pixel outside": ({"frame": 1, "kind": "stroke", "target": "free_surface", "pixels": [[10, 10], [500, 10]],
                       "camera": CAMERA}, "edits[0].pixels[1]"),
    "no camera": ({"frame": 1, "kind": "stroke", "target": "free_surface", "pixels": [[10, 10], [50, 10]]},
                  "edits[0].camera"),
    "no mesh file": ({"frame": 1, "kind": "patch", "mesh": "missing.obj"}, "edits[0].mesh"),
    "not a mesh": ({"frame": 1, "kind": "patch", "mesh": "notes.obj"}, "edits[0].mesh"),
    "misses the liquid": ({"frame": 1, "kind": "drag", "camera": CAMERA, "from": [5, 5], "to": [6, 6]}, "edits[0].from"),
}


@pytest.mark.parametrize("case", sorted(BAD_3D))
def test_bad_3d_edits_exit_2(tank3d_seq, tmp_path, case):
    (tmp_path / "notes.obj").write_text("this is not a mesh\n")
    edit, where = BAD_3D[case]
    sess = write(tmp_path, {"version": 1, "edits": [edit]})
    rc, _, err = cli("edit", tank3d_seq, sess, "--out", tmp_path / "o", "--keyframe-only")
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and where in lines[0], err
    assert not (tmp_path / "o").exists()
