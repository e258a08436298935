"""Bad edit sessions through ``liquidctl edit``: exit 2, one line naming the file, the edit and the field."""
import json

import pytest

from badinput import digest, refused, run, write_json
from liquidctl.simulate import simulate
from sim.scene import load_scene

STROKE = {"frame": 2, "kind": "stroke", "target": "free_surface", "points": [[0.3, 0.4], [0.5, 0.5], [0.7, 0.4]]}
DRAG = {"frame": 1, "kind": "drag", "from": [0.2, 0.3], "to": [0.22, 0.38]}
CAM = {"eye": [0.5, 0.9, 2.4], "target": [0.5, 0.4, 0.5], "up": [0.0, 1.0, 0.0], "fov_deg": 40.0,
       "width": 320, "height": 240}
SCREEN = {"frame": 1, "kind": "stroke", "target": "free_surface", "pixels": [[100, 120], [160, 110], [220, 120]],
          "camera": CAM}
ZIGZAG = [[0.05 + 0.9 * (i % 2), 0.05 + 0.9 * ((i // 2) % 2)] for i in range(20000)]


@pytest.fixture(scope="module")
def seq2(tmp_path_factory):
    out = tmp_path_factory.mktemp("s2") / "tank"
    simulate(load_scene("tank2d").with_resolution(12).with_frames(5), out)
    return out


@pytest.fixture(scope="module")
def seq3(tmp_path_factory):
    out = tmp_path_factory.mktemp("s3") / "tank3d"
    simulate(load_scene("tank3d").with_resolution(12).with_frames(2), out)
    return out


def p(**kw):
    return {**STROKE, "params": kw}


def cam(**kw):
    return {**SCREEN, "camera": {**CAM, **kw}}


CASES_2D = {
    "drag from air": ({"frame": 1, "kind": "drag", "from": [0.2, 0.9], "to": [0.22, 0.95]}, "edits[0].from"),
    "ramp_slope high": (p(ramp_slope=5), "edits[0].params.ramp_slope"),
    "ramp_slope negative": (p(ramp_slope=-1), "edits[0].params.ramp_slope"),
    "n_a 1e9": (p(n_a=1e9), "edits[0].params.n_a"),
    "warp_steps 1e9": (p(warp_steps=1e9), "edits[0].params.warp_steps"),
    "max_iter 1e9": (p(max_iter=10 ** 9), "edits[0].params.max_iter"),
    "n_bases 0": (p(n_bases=0), "edits[0].params.n_bases"),
    "n_a fraction": (p(n_a=2.5), "edits[0].params.n_a"),
    "f0 zero": (p(f0=0), "edits[0].params.f0"),
    "width huge": (p(width=1e6), "edits[0].params.width"),
    "gtol": (p(gtol=2), "edits[0].params.gtol"),
    "epsilon": (p(epsilon=1e9), "edits[0].params.epsilon"),
    "w_l": (p(w_l=-1), "edits[0].params.w_l"),
    "window 0": (p(window=0), "edits[0].params.window"),
    "window before start": (p(window=3), "edits[0].params.window"),
    "unknown param": (p(stiffness=1), "edits[0].params.stiffness"),
    "param string": (p(f0="big"), "edits[0].params.f0"),
    "param bool": (p(f0=True), "edits[0].params.f0"),
    "params list": ({**STROKE, "params": [1]}, "edits[0].params"),
    "param NaN": ('{"version": 1, "edits": [{"frame": 2, "kind": "drag", "from": [0.2, 0.3], "to": [0.2, 0.4], '
                  '"params": {"f0": NaN}}]}', "edits[0].params.f0"),
    "pionts": ({k: v for k, v in {**STROKE, "pionts": STROKE["points"]}.items() if k != "points"}, "edits[0].pionts"),
    "extra key": ({**DRAG, "speed": 3}, "edits[0].speed"),
    "unknown top key": ({"version": 1, "edits": [DRAG], "author": "me"}, "author"),
    "version 2": ({"version": 2, "edits": [DRAG]}, "version"),
    "no edits": ({"version": 1, "edits": []}, "edits"),
    "edits object": ({"version": 1, "edits": {"0": DRAG}}, "edits"),
    "edit not object": ({"version": 1, "edits": [3]}, "edits[0]"),
    "top level list": ([DRAG], "session"),
    "frame negative": ({**DRAG, "frame": -1}, "edits[0].frame"),
    "frame float": ({**DRAG, "frame": 1.5}, "edits[0].frame"),
    "frame bool": ({**DRAG, "frame": True}, "edits[0].frame"),
    "frame past end": ({**DRAG, "frame": 5}, "edits[0].frame"),
    "kind": ({**DRAG, "kind": "push"}, "edits[0].kind"),
    "target": ({**STROKE, "target": "top"}, "edits[0].target"),
    "outside": ({**STROKE, "points": [[0.3, 0.4], [3.0, 0.4]]}, "edits[0].points[1]"),
    "point 3 coords": ({**STROKE, "points": [[0.3, 0.4, 0.1], [0.5, 0.4, 0.1]]}, "edits[0].points[0]"),
    "zero length": ({**STROKE, "points": [[0.3, 0.4], [0.3, 0.4]]}, "edits[0].points"),
    "20000-point stroke": ({**STROKE, "points": ZIGZAG}, "needs ~"),
    "drag no to": ({k: v for k, v in DRAG.items() if k != "to"}, "edits[0].to"),
    "drag from string": ({**DRAG, "from": "here"}, "edits[0].from"),
    "screen stroke in 2D": ({**SCREEN}, "edits[0].pixels"),
    "patch in 2D": ({"frame": 1, "kind": "patch", "mesh": "p.obj"}, "edits[0].kind"),
    "theta wrong shape": ({**DRAG, "solution": {"theta": [[1.0, 2.0, 3.0]]}}, "edits[0].solution.theta[0]"),
    "theta NaN": ('{"version": 1, "edits": [{"frame": 1, "kind": "drag", "from": [0.2, 0.3], "to": [0.2, 0.4], '
                  '"solution": {"theta": [[NaN, 1, 0, 0, 0, 1]]}}]}', "edits[0].solution.theta[0]"),
    "theta not rows": ({**DRAG, "solution": {"theta": [1, 2]}}, "edits[0].solution.theta"),
    "theta empty": ({**DRAG, "solution": {"theta": []}}, "edits[0].solution.theta"),
    "solution params": ({**DRAG, "solution": {"theta": [[6, 4, 0, 0, 0, 1]], "params": {"n_a": -1}}},
                        "edits[0].solution.params.n_a"),
    "malformed JSON": ('{"version": 1, "edits": [', "json"),
    "not utf-8": (b"\xff\xfe{}", "file"),
}


def session_file(tmp_path, obj):
    f = tmp_path / "session.json"
    if isinstance(obj, bytes):
        f.write_bytes(obj)
        return f
    if isinstance(obj, dict) and "version" not in obj or isinstance(obj, dict) and "kind" in obj:
        obj = {"version": 1, "edits": [obj]}
    return write_json(f, obj)


@pytest.mark.parametrize("case", sorted(CASES_2D))
def test_bad_session_2d(seq2, tmp_path, case):
    obj, where = CASES_2D[case]
    f = session_file(tmp_path, obj)
    before = digest(seq2, f)
    rc, _, err = run("edit", seq2, f, "--out", tmp_path / "ed", "--keyframe-only")
    refused(rc, err, f, where)
    assert digest(seq2, f) == before and not (tmp_path / "ed").exists()


CASES_3D = {
    "up parallel": (cam(up=[0.0, -0.5, -1.9]), "edits[0].camera.up"),
    "up zero": (cam(up=[0.0, 0.0, 0.0]), "edits[0].camera.up"),
    "fov 1e-12": (cam(fov_deg=1e-12), "edits[0].camera.fov_deg"),
    "fov 200": (cam(fov_deg=200), "edits[0].camera.fov_deg"),
    "width 0": (cam(width=0), "edits[0].camera.width"),
    "height huge": (cam(height=100000), "edits[0].camera.height"),
    "eye at target": (cam(eye=CAM["target"]), "edits[0].camera.eye"),
    "eye NaN": ('{"version": 1, "edits": [{"frame": 1, "kind": "stroke", "target": "free_surface", '
                '"pixels": [[1, 1], [5, 5]], "camera": {"eye": [NaN, 0, 0], "target": [0, 0, 1], "up": [0, 1, 0], '
                '"width": 32, "height": 32}}]}', "edits[0].camera.eye"),
    "camera not object": ({**SCREEN, "camera": "front"}, "edits[0].camera"),
    "pixel outside": ({**SCREEN, "pixels": [[10, 10], [400, 10]]}, "edits[0].pixels[1]"),
    "screen drag pixel": ({"frame": 1, "kind": "drag", "camera": CAM, "from": [10, 10, 3], "to": [20, 20]},
                          "edits[0].from"),
    "20000-pixel stroke": ({**SCREEN, "pixels": [[(i % 2) * 319, (i // 2 % 2) * 239] for i in range(20000)]},
                           "needs ~"),
}


@pytest.mark.parametrize("case", sorted(CASES_3D))
def test_bad_session_3d(seq3, tmp_path, case):
    obj, where = CASES_3D[case]
    f = session_file(tmp_path, obj)
    before = digest(seq3, f)
    rc, _, err = run("edit", seq3, f, "--out", tmp_path / "ed", "--keyframe-only")
    refused(rc, err, f, where)
    assert digest(seq3, f) == before and not (tmp_path / "ed").exists()


def test_session_file_missing_or_a_directory(seq2, tmp_path):
    rc, _, err = run("edit", seq2, tmp_path / "none.json", "--out", tmp_path / "ed")
    refused(rc, err, "none.json", "file")
    (tmp_path / "dir.json").mkdir()
    rc, _, err = run("edit", seq2, tmp_path / "dir.json", "--out", tmp_path / "ed")
    refused(rc, err, "dir.json")


def test_edits_out_of_frame_order_are_accepted_and_kept_as_written(seq2, tmp_path):
    f = write_json(tmp_path / "s.json", {"version": 1, "edits": [STROKE, DRAG]})
    rc, out, err = run("edit", seq2, f, "--out", tmp_path / "ed", "--keyframe-only")
    assert rc == 0, err
    saved = json.loads((tmp_path / "ed" / "session.json").read_text())["edits"]
    assert [e["frame"] for e in saved] == [2, 1]
    report = json.loads((tmp_path / "ed" / "report.json").read_text())["edits"]
    assert [(r["edit"], r["frame"]) for r in report] == [(1, 1), (0, 2)]
