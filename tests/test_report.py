"""``liquidctl report SEQ [--plot PNG]``: an edited sequence's report as a table and a picture."""
from __future__ import annotations

import json

import imageio.v3 as iio
import numpy as np
import pytest

from badinput import digest, refused, run
from liquidctl.simulate import simulate
from sim.scene import parse_scene

SCENE = {"dim": 2, "size": [1.0, 1.0], "resolution": 16, "fps": 30, "frames": 4,
         "liquid": [{"box": {"min": [0.0, 0.0], "max": [1.0, 0.4]}}]}
DRAG = {"frame": 2, "kind": "drag", "from": [0.5, 0.38], "to": [0.5, 0.5], "params": {"window": 2}}
STROKE = {"frame": 1, "kind": "stroke", "target": "free_surface",
          "points": [[0.3, 0.41], [0.4, 0.5], [0.5, 0.53], [0.6, 0.5], [0.7, 0.41]]}


@pytest.fixture(scope="module")
def seqs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("report")
    parent = tmp / "parent"
    simulate(parse_scene(SCENE, "report-test"), parent)
    out = {"parent": parent}
    for name, edits, flags in (("full", [DRAG], []), ("keyframe", [DRAG, STROKE], ["--keyframe-only"])):
        session = tmp / f"{name}.json"
        session.write_text(json.dumps({"version": 1, "edits": edits}))
        rc, _, err = run("edit", parent, session, "--out", tmp / name, *flags)
        assert rc == 0, err
        out[name] = tmp / name
    return out


def test_report_records_the_objective_per_iteration(seqs):
    for name in ("full", "keyframe"):
        for e in json.loads((seqs[name] / "report.json").read_text())["edits"]:
            hist = e["objective_history"]
            assert hist[0] == e["objective_before"] and hist[-1] == e["objective_after"]
            assert 2 <= len(hist) <= e["iterations"] + 1
            assert all(b <= a for a, b in zip(hist, hist[1:]))       # LM accepts only steps that lower E


def test_table_lists_every_edit_with_its_numbers(seqs):
    rc, out, err = run("report", seqs["keyframe"])
    assert rc == 0, err
    edits = json.loads((seqs["keyframe"] / "report.json").read_text())["edits"]
    lines = out.splitlines()
    assert "2 edits (keyframe mode)" in lines[0]
    header = lines[1].split()
    for col in ("edit", "frame", "kind", "status", "iterations", "E_before", "E_after", "solve", "warp", "volume%"):
        assert col in header
    for col in ("blend", "guided", "resimulate", "realised%", "achieved%", "target"):
        assert col not in header                                 # no edit of a keyframe-only run has them
    rows = lines[3:]
    assert len(rows) == 2
    # applied in frame order: the stroke (frame 1) before the drag (frame 2)
    for row, e in zip(rows, sorted(edits, key=lambda e: e["frame"])):
        cells = row.split()
        assert cells[:3] == [str(e["edit"]), str(e["frame"]), e["kind"]]
        assert str(e["iterations"]) in cells and f"{e['objective_after']:.4g}" in cells
        assert f"{e['solve_ms']:.0f}" in cells and f"{100 * e['volume_change']:+.2f}" in cells


def test_full_edit_table_and_plot(seqs, tmp_path):
    e = json.loads((seqs["full"] / "report.json").read_text())["edits"][0]
    before = digest(seqs["full"])
    rc, out, err = run("report", seqs["full"], "--plot", tmp_path / "r.png")
    assert rc == 0, err
    head, row = out.splitlines()[1].split(), out.splitlines()[3].split()
    for key in ("blend_ms", "guided_ms", "resimulate_ms", "total_ms"):
        assert f"{e[key]:.0f}" in row
    assert f"{100 * e['realised_fraction']:.0f}" == row[head.index("realised%")]
    assert "achieved%" not in head and "target" not in head      # a velocity edit's columns: none here
    img = iio.imread(tmp_path / "r.png")
    assert img.shape[:2] == (400, 1300)
    # drawn, not blank: the coloured lines and bars leave many distinct colours
    assert len(np.unique(img[..., :3].reshape(-1, 3), axis=0)) > 50
    assert digest(seqs["full"]) == before and sorted(p.name for p in tmp_path.iterdir()) == ["r.png"]


def test_a_null_realised_fraction_reads_as_none(seqs, tmp_path):
    """``liquidctl edit`` writes ``realised_fraction: null`` when the design moved no surface by more than a
    cell (docs/formats.md): the report shows it as '-' and still plots."""
    import shutil

    seq = tmp_path / "still"
    shutil.copytree(seqs["full"], seq)
    rep = json.loads((seq / "report.json").read_text())
    rep["edits"][0]["realised_fraction"] = None
    (seq / "report.json").write_text(json.dumps(rep))
    rc, out, err = run("report", seq, "--plot", tmp_path / "r.png")
    assert rc == 0, err
    head, row = out.splitlines()[1].split(), out.splitlines()[3].split()
    assert "realised%" not in head and len(row) == len(head)           # the only edit has none: no column
    assert (tmp_path / "r.png").is_file()
    rep["edits"][0]["volume_change"] = None                             # a number that is never null
    (seq / "report.json").write_text(json.dumps(rep))
    rc, _, err = run("report", seq)
    refused(rc, err, "report.json", "edits[0].volume_change")


def test_info_of_an_edited_sequence_names_its_edits(seqs):
    for name, line in (("keyframe", "edits: 2 (keyframe mode;"), ("full", "edits: 1 (full mode;")):
        rc, out, err = run("info", seqs[name])
        assert rc == 0, err
        assert any(ln.startswith(line) for ln in out.splitlines()), out
    rc, out, _ = run("info", seqs["parent"])
    assert rc == 0 and "edits:" not in out


def test_table_keeps_a_column_that_one_edit_has():
    from liquidctl.report import report_table

    rep = {"edits": [{"edit": 0, "frame": 3, "kind": "stroke", "status": "plateau", "iterations": 12,
                      "objective_before": 40.0, "objective_after": 2.0, "solve_ms": 900.0, "volume_change": 0.001},
                     {"edit": 1, "frame": 5, "kind": "velocity", "status": "done", "velocity_ms": 30.0,
                      "achieved_fraction": 0.97, "target": [1.0, 0.0]}]}
    lines = report_table(rep).splitlines()
    head = lines[0].split()
    stroke, velocity = lines[2].split(), lines[3].split()
    assert head[-2:] == ["achieved%", "target"] and velocity[-2:] == ["97", "(1,0)"] and stroke[-2:] == ["-", "-"]
    assert velocity[head.index("velocity")] == "30" and stroke[head.index("solve")] == "900"
    assert "guided" not in head and "realised%" not in head


def test_bad_report_inputs_exit_2_in_one_line(seqs, tmp_path):
    rc, _, err = run("report", seqs["parent"])
    refused(rc, err, "report.json", "no edits")
    rc, _, err = run("report", tmp_path / "nowhere")
    refused(rc, err, "nowhere")
    rc, _, err = run("report", seqs["keyframe"], "--plot", tmp_path / "r.jpg")
    refused(rc, err, "--plot", "r.jpg")
    rc, _, err = run("report", seqs["keyframe"], "--plot", seqs["keyframe"] / "r.png")
    refused(rc, err, "--plot", "inside the input")
    for text, field in (("{not json", "unreadable"), ('{"mode": "full", "edits": []}', "lists no edits"),
                        ('{"edits": [{"edit": 0, "frame": 1, "solve_ms": "fast"}]}', "edits[0].solve_ms"),
                        ('{"edits": [{"edit": 0}]}', "edits[0].frame")):
        bad = tmp_path / "bad"
        if not bad.exists():
            import shutil
            shutil.copytree(seqs["keyframe"], bad)
        (bad / "report.json").write_text(text)
        rc, _, err = run("report", bad)
        refused(rc, err, "report.json" if "json" in text or "edits" in field else "", field)
