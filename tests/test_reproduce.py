"""``liquidctl reproduce``: the paper's four scenes (§7, Table 1) simulated, edited by their shipped
sessions and rendered, at a tiny resolution; the built-ins and bad input."""
import dataclasses
import json

import numpy as np
import pytest

from liquidctl import reproduce as rp
from liquidctl.cli import main
from liquidctl.session import Session
from sim.builtins import builtin_grid
from sim.scene import load_scene
from sim.sequence import Sequence

# the paper's Table 1 grids, vertical axis last, and ours (y up)
TABLE1 = {"washer": ((240, 32, 160), (240, 160, 32)), "lighthouse": ((320, 320, 64), (320, 64, 320)),
          "waterfall": ((240, 160, 400), (240, 400, 160)), "spirits": ((200, 200, 300), (200, 300, 200))}
# a tiny run of each: resolution (cells along the longest axis) and frames (past the last keyframe; the
# washer's five, for the arched liquid to land in the tub). The washer at 44: at 40 its designed keyframe
# put 1e-5 m³ over the partition with the eager CSG and none with the compiled one or all-eager kernels
# (rounding changes where its solve stops); at 44 all three put 1e-4 to 4e-4 m³ there, and more at the end
TINY = {"washer": (44, 26), "lighthouse": (28, 44), "waterfall": (42, 50), "spirits": (30, 34)}


@pytest.fixture(autouse=True)
def _one_thread(one_thread):
    yield


def read_png(path):
    from PIL import Image
    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"), dtype=np.int16)


def moved_fraction(a: dict, b: dict, dx: float) -> float:
    """The fraction of the particles of frame a that frame b holds more than a quarter cell away
    (matched by id where the frames carry ids, by index where they do not)."""
    if "id" in a and "id" in b:
        _, ia, ib = np.intersect1d(a["id"], b["id"], return_indices=True)
        xa, xb = a["x"][ia], b["x"][ib]
    else:
        assert len(a["x"]) == len(b["x"])
        xa, xb = a["x"], b["x"]
    return float((np.linalg.norm(np.asarray(xb) - np.asarray(xa), axis=1) > 0.25 * dx).mean())


@pytest.mark.parametrize("name", sorted(rp.SCENES))
def test_builtins_have_the_table1_grids_and_scale_down(name, capsys):
    paper, ours = TABLE1[name]
    assert builtin_grid(name) == ours and sorted(paper) == sorted(ours)
    assert main(["scenes"]) == 0
    line = next(l for l in capsys.readouterr().out.splitlines() if l.startswith(name + " "))
    assert "x".join(map(str, ours)) in line and "x".join(map(str, paper)) in line
    r = max(ours) // 4                             # --resolution (cells along the longest axis) scales it down
    small = load_scene(name, resolution=r)
    assert small.shape == tuple(round(n * r / max(ours)) for n in ours)


@pytest.mark.parametrize("name", sorted(rp.SCENES))
def test_tiny_reproduction(name, tmp_path, capsys, monkeypatch):
    """Simulate, apply the session (blend, guided re-simulation, resume), render; the table has Table 1's
    columns, the keyframe images change where the edit acts, and the edit does what the session means."""
    res, frames = TINY[name]
    out = tmp_path / "out"
    video = name == "washer"                     # one mp4 is enough to check the side-by-side video
    args = ["reproduce", name, "--resolution", str(res), "--frames", str(frames), "--out", str(out), "--width", "96"]
    assert main(args + ["--progress"] + ([] if video else ["--no-video"])) == 0
    printed = capsys.readouterr().out
    # --progress: a line per frame of the parent and of each pass (a paper-grid run's frames take minutes)
    assert f"{name} parent: frame {frames - 1}/{frames - 1} simulated (" in printed
    k1 = min(e["frame"] for e in json.loads(rp.SCENES[name].session.read_text())["edits"])
    assert f"{name} pass 1: frame {k1}/{frames - 1} guided (" in printed
    assert f"{name} pass 1: edit 0 at frame {k1}: " in printed
    table = json.loads((out / "table.json").read_text())
    assert table["columns"] == list(rp.COLUMNS)
    rows = [r for r in table["rows"] if r["scene"] == name]
    assert rows and all(set(rp.COLUMNS) <= set(r) for r in rows)
    session = json.loads(rp.SCENES[name].session.read_text())
    assert len(rows) == len(session["edits"])
    for r in rows:
        assert r["grid"] == "x".join(map(str, load_scene(name, res).shape))
        assert r["particles"] > r["downsampled"] > 0 and r["iterations"] >= 1
        assert r["opt_ms"] > 0 and r["warp_ms"] > 0
        assert name in printed
    summary = json.loads((out / name / "summary.json").read_text())
    keyframe_of = Sequence.open(out / name / "parent")
    # the waterfall's curtain is a cell thick: its passes change 5 and 11 of the tiny image's 6,912
    # pixels here (the others' edits over 7)
    shows = 0.0003 if name == "waterfall" else 0.001
    for p_i, k in enumerate(sorted({e["frame"] for e in session["edits"]}), 1):
        before, designed, after = (read_png(out / name / f"keyframe_{k:06d}_{tag}.png")
                                   for tag in ("before", "designed", "after"))
        assert before.shape == designed.shape == after.shape and before.shape[1] == 96
        assert (np.abs(before - designed).max(axis=2) > 50).mean() > shows      # the edit shows
        assert (out / name / f"before_after_{k:06d}.png").is_file()
        # ... and the pass's re-simulated keyframe is spliced in: the liquid there is not its parent's.
        # Measured on the particles, not the pixels: at these grids how much of the edit the guided
        # re-simulation realises shifts from one CPU's rounding to another's.
        resimulated = Sequence.open(out / name / f"pass{p_i}")
        assert moved_fraction(keyframe_of.read_frame(k), resimulated.read_frame(k), summary["dx"]) > 0.1
        keyframe_of = resimulated
    if video:
        assert (out / name / "before_after.mp4").stat().st_size > 1000
        check_a_rerun_reuses_finished_passes(args, out, name, table, capsys)
        check_an_interrupted_pass_resumes(args, out, name, table, capsys, monkeypatch)
    # the intended effect, measured at each pass's keyframe and at the last frame: never the wrong way,
    # and the edited animation ends with more of it (spirits: the surface nearer the patch)
    effects = summary["effects"]
    assert effects
    if name == "spirits":
        # the face rises on the surface: its designed keyframe is nearer the patch (the droplets are
        # two cells across at this grid, too coarse for the heads to be measured, and whether the
        # re-simulation keeps the face here turns on rounding: with torch's unvectorised kernels it
        # does not)
        assert all(e["designed"] < e["before"] for e in effects[1:]), effects
    elif name == "waterfall":
        # at this grid (4.8 cm cells) the curtain is a cell thick and falls past both boxes: the first
        # pass's designed keyframe bends it into the middle box. What the re-simulations make of it,
        # and the second pass, are measured at the preview scale (the README's "What the edits did")
        assert effects[0]["by_box"]["before"] == [0.0, 0.0], effects
        assert effects[0]["by_box"]["designed"][0] > 0, effects
        assert effects[0]["falls_short"] == [], effects
        # each lower box on its own too (they do not overlap, so they add up to the union)
        for e in effects:
            assert set(e["by_box"]) == set(e) & {"before", "after", "designed"}
            for tag, per_box in e["by_box"].items():
                assert len(per_box) == 2 and sum(per_box) == pytest.approx(e[tag], rel=1e-12, abs=1e-15)
    else:
        assert all(e["after"] >= e["before"] for e in effects), effects
        assert all(e["after"] > e["before"] for e in effects if e["frame"] == frames - 1), effects
        assert all(e["falls_short"] == [] for e in effects), effects


def check_a_rerun_reuses_finished_passes(args, out, name, table, capsys):
    """Run again: the parent and every finished pass are reused (their frames untouched, the same
    table); a pass is not reused once its input, its edits or its sequence differ."""
    root = out / name
    stamp = {f: f.stat().st_mtime_ns for f in root.glob("pass*/frames/*.npz")}
    assert stamp
    assert main(args + ["--no-video"]) == 0
    assert f"{name} pass 1: reused" in capsys.readouterr().out
    assert json.loads((out / "table.json").read_text())["rows"] == table["rows"]
    assert {f: f.stat().st_mtime_ns for f in stamp} == stamp
    scene, session = rp.load(rp.SCENES[name], False, *TINY[name])
    first = rp.passes(session)[0]
    sub = Session([e for _, e in first.edits], session.source)
    parent, dest = Sequence.open(root / "parent"), root / "pass1"
    assert rp.finished_pass(dest, parent, sub) is not None
    other = Session([dataclasses.replace(e, params=dataclasses.replace(e.params, width=e.params.width + 1))
                        for e in sub.edits], session.source)
    assert rp.finished_pass(dest, parent, other) is None                 # other edits
    assert rp.finished_pass(dest, Sequence.open(dest), sub) is None      # another input
    mark = dest / rp.PASS_MARK
    for torn in (mark.read_text()[:50], "[]"):
        mark.write_text(torn)
        assert rp.finished_pass(dest, parent, sub) is None               # a torn or foreign record


def test_preview_and_full_grids():
    """The default is the preview scale, --full the paper's grid; every session validates on both."""
    for name, r in rp.SCENES.items():
        scene, session = rp.load(r, False, None, None)
        assert max(scene.shape) == r.preview and session.edits
    washer = rp.SCENES["washer"]
    scene, _ = rp.load(washer, True, None, None)
    assert scene.shape == TABLE1["washer"][1]


@pytest.mark.parametrize("args, needle", [
    (["nosuch"], "unknown scene 'nosuch'"),
    (["washer", "--all"], "not both"),
    ([], "name a scene"),
    (["washer", "--resolution", "0"], "--resolution"),
    (["washer", "--resolution", "1"], "--resolution"),
    (["washer", "--resolution", "40", "--full"], "--full"),
    (["washer", "--frames", "10"], "--frames"),
    (["washer", "--width", "4"], "--width"),
])
def test_bad_input_is_one_line_exit_2(args, needle, tmp_path, capsys):
    assert main(["reproduce", *args, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert needle in err and err.count("\n") == 1
    assert not (tmp_path / "o").exists()


def test_unwritable_out_is_exit_2(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    assert main(["reproduce", "washer", "--out", str(f / "sub")]) == 2
    err = capsys.readouterr().err
    assert "--out" in err and err.count("\n") == 1
    assert main(["reproduce", "washer", "--out", str(f)]) == 2
    assert "--out" in capsys.readouterr().err
    assert main(["reproduce", "washer", "--out", str(tmp_path / "o"), "--gallery", str(f / "g")]) == 2
    err = capsys.readouterr().err
    assert "--gallery" in err and err.count("\n") == 1 and not (tmp_path / "o").exists()


def test_sessions_keep_their_reach_in_metres_at_other_grids():
    """At twice the preview's cells per axis a stroke is designed on the preview's grid, as written; a
    patch on the grid itself with f0 halved; the preview runs the session as written."""
    washer, spirits = rp.SCENES["washer"], rp.SCENES["spirits"]
    _, preview = rp.load(washer, False, None, None)
    _, fine = rp.load(washer, False, 2 * washer.preview, None)
    (a,), (b,) = preview.edits, fine.edits
    written = json.loads(washer.session.read_text())["edits"][0]["params"]
    assert a.params.width == written["width"] and a.params.f0 == written["f0"] and a.params.design_resolution == 0
    assert b.params == dataclasses.replace(a.params, design_resolution=washer.preview)
    # what the pass's saved session records is what ran
    assert b.raw["params"] == {**written, "design_resolution": washer.preview}
    _, p1 = rp.load(spirits, False, None, None)
    _, p2 = rp.load(spirits, False, 2 * spirits.preview, None)
    for a, b in zip(p1.edits, p2.edits):
        assert a.kind == "patch" and b.params == dataclasses.replace(a.params, f0=a.params.f0 / 2)
        assert b.raw["params"]["f0"] == pytest.approx(a.params.f0 / 2)


def test_a_grid_too_fine_for_the_session_is_exit_2(tmp_path, capsys, monkeypatch):
    """A velocity edit's 40-cell radius at twice its preview's cells would be 80 cells (at most 64):
    refused in one line before anything runs, not after the pass when its saved session is reloaded
    (on a machine with the memory for that grid)."""
    from sim import limits
    monkeypatch.setattr(limits, "machine_memory", lambda: 1024 * limits.GB)
    session = json.loads(rp.SCENES["washer"].session.read_text())
    session["edits"].append({"frame": 30, "kind": "velocity", "region": [[0.3, 0.25, 0.08]],
                             "velocity": [0.5, 0.0, 0.0], "params": {"radius": 40}})
    monkeypatch.setattr(rp, "SESSIONS", tmp_path)
    (tmp_path / "washer_session.json").write_text(json.dumps(session))
    out = tmp_path / "out"
    assert main(["reproduce", "washer", "--resolution", str(2 * rp.SCENES["washer"].preview),
                 "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--resolution" in err[0] and "radius scales to 80" in err[0], err
    assert not (out / "washer" / "parent").exists()


def test_patch_distance_is_exact_far_from_the_liquid():
    """The spirits' measure: patch points 2 … 20 cells above a flat pool read their height over it
    (the level set redistanced over the grid: with an 8-cell band the farther points read 1000 cells)."""
    scene = load_scene("spirits", 40)
    model = scene.model()
    h, (nx, ny, nz) = model.grid.dx, model.grid.shape
    top = 10 * h
    axes = [np.arange(0.25, n, 0.5) * h for n in (nx, 20, nz)]
    x = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    x = x[x[:, 1] < top]
    k = np.arange(2, 21)
    points = np.stack([np.full(len(k), 0.5 * nx * h), top + k * h, np.full(len(k), 0.5 * nz * h)], -1)
    got = rp.measure({"kind": "patch_distance", "points": points.tolist()}, model, x)
    assert got == pytest.approx(k.mean() * h, abs=0.6 * h)


def check_an_interrupted_pass_resumes(args, out, name, table, capsys, monkeypatch):
    """A pass is its edits up to the keyframe, then a resumed simulation: stopped there, the next run
    goes on from the frame it reached. The frames are those of the edit applied in one go, bit for bit."""
    import shutil

    import liquidctl.simulate as simulate_module
    from liquidctl.edit import edit_sequence

    root = out / name
    scene, session = rp.load(rp.SCENES[name], False, *TINY[name])
    first = rp.passes(session)[0]
    parent, dest = Sequence.open(root / "parent"), root / "pass1"
    shutil.rmtree(dest)
    real, calls = simulate_module.advance_to, []

    def stop_after_two(*a, **k):
        if len(calls) == 2:
            raise KeyboardInterrupt
        calls.append(1)
        return real(*a, **k)

    monkeypatch.setattr(simulate_module, "advance_to", stop_after_two)
    assert main(args + ["--no-video"]) == 130
    capsys.readouterr()
    stopped = Sequence.open(dest)
    assert stopped.frames_written == first.frame + 3 and not stopped.manifest["complete"]
    assert (dest / rp.PASS_HEAD).is_file() and not (dest / rp.PASS_MARK).exists()
    monkeypatch.setattr(simulate_module, "advance_to", real)
    assert main(args + ["--no-video"]) == 0
    assert f"{name} pass 1: resuming {dest} at frame {first.frame + 3}" in capsys.readouterr().out
    resumed = Sequence.open(dest, require_complete=True)
    report = json.loads((dest / "report.json").read_text())
    assert report["edits"][0]["changed_frames"][1] == resumed.frames_written - 1
    timings = {"opt_ms", "warp_ms"}                 # the edit was solved again, in another time
    rows = json.loads((out / "table.json").read_text())["rows"]
    assert [{k: v for k, v in r.items() if k not in timings} for r in rows] == \
        [{k: v for k, v in r.items() if k not in timings} for r in table["rows"]]
    whole = root / "whole"
    edit_sequence(parent, Session([e for _, e in first.edits], session.source), whole, "full", require_success=True)
    whole = Sequence.open(whole, require_complete=True)
    assert whole.frames_written == resumed.frames_written
    for k in range(whole.frames_written):
        a, b = resumed.read_frame(k), whole.read_frame(k)
        assert set(a) == set(b) and all(np.array_equal(a[f], b[f]) for f in a), k


def test_shortfalls_follow_what_each_edit_means():
    """Volumes and heights are meant to rise, a patch distance to fall; only the judged tags count, and
    with ``pass_boxes`` pass p counts its own box alone."""
    volume, distance = {"kind": "volume_in"}, {"kind": "patch_distance"}
    assert rp.shortfalls({"before": 1.0, "designed": 2.0, "after": 1.0}, volume, ("designed",)) == []
    assert rp.shortfalls({"before": 1.0, "designed": 2.0, "after": 1.0}, volume, ("designed", "after")) == ["after"]
    assert rp.shortfalls({"before": 1.0, "designed": 0.5, "after": 2.0}, volume, ("designed", "after")) == \
        ["designed"]
    assert rp.shortfalls({"before": 1.0, "designed": 0.5, "after": 2.0}, distance, ("designed", "after")) == \
        ["after"]
    boxes = dict(volume, pass_boxes=True)
    entry = {"pass": 2, "before": 1.0, "after": 1.5, "by_box": {"before": [1.0, 0.0], "after": [1.5, 0.0]}}
    assert rp.shortfalls(entry, boxes, ("after",)) == ["after"]         # the union rose, the second box did not
    assert rp.shortfalls({**entry, "pass": 1}, boxes, ("after",)) == []    # the first box rose
    # a scene judged box by box has a box for each of its passes
    for rep in rp.SCENES.values():
        if rep.effect.get("pass_boxes"):
            assert len(rp.passes(rp.load(rep, False, None, None)[1])) == len(rep.effect["boxes"])


def test_check_exits_1_naming_each_shortfall(tmp_path, capsys, monkeypatch):
    """``reproduce --check``: every scene's summary is read after the runs; an effect that fell short is
    one line on stderr and exit 1; without --check the same run exits 0."""
    def fake(name, out, *a, **k):
        short = ["after"] if name == "lighthouse" else []
        effect = {"pass": 1, "frame": 42, "measure": "liquid height at the lighthouse (m)", "falls_short": short}
        (out / name).mkdir(parents=True, exist_ok=True)
        (out / name / "summary.json").write_text(json.dumps({"effects": [effect]}))
        return []

    monkeypatch.setattr(rp, "reproduce", fake)
    out = tmp_path / "out"
    assert main(["reproduce", "--all", "--out", str(out)]) == 0
    capsys.readouterr()
    assert main(["reproduce", "--all", "--check", "--out", str(out)]) == 1
    assert capsys.readouterr().err.splitlines() == [
        "check: lighthouse pass 1 (frame 42): liquid height at the lighthouse (m) falls short in the re-simulation"]
    assert main(["reproduce", "washer", "--check", "--out", str(out)]) == 0
