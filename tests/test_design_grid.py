"""Keyframe design on a coarser grid (``params.design_resolution``; the paper's Table 1 designs on a
quarter of the simulation's cells per axis)."""
import json

import pytest
import torch

from liquidctl.controls import stroke
from liquidctl.keyframe import EditParams, design_dx, design_frame, design_model, design_set, edit_keyframe
from sim.levelset import particle_levelset, redistance
from sim.scene import load_scene
from sim.sequence import Sequence
from test_cli import cli
from test_edit_cli import STROKE, tank_seq, write  # noqa: F401 (tank_seq: the module fixture)
from test_keyframe import bump, nearest, tank


def test_design_model_is_the_coarser_grid_of_the_same_domain_and_pose():
    scene = load_scene("washer", 120)
    model = scene.model().at(0.4)
    assert design_model(model, EditParams()) is model
    d = design_model(model, EditParams(design_resolution=60))
    assert d.grid.shape == (60, 40, 8) and d.grid.dx == pytest.approx(0.02)
    for R in (0, 60, 47):                      # the cell the session's checks and the editor's patch scale use
        assert design_dx(model, EditParams(design_resolution=R)) == design_model(model, EditParams(
            design_resolution=R)).grid.dx
    assert d.t == model.t and d.solids.t == model.solids.t and d.params == model.params
    # the partition and the agitator at the same pose fill as much of the domain on either grid
    fine, coarse = model.solid_cells.double().mean(), d.solid_cells.double().mean()
    assert 0.05 < coarse and abs(float(coarse / fine) - 1) < 0.1, (float(fine), float(coarse))
    # an axis the design cells do not divide is covered to its wall: the lighthouse's 0.64 m at 0.1 m cells
    lh = load_scene("lighthouse", 64).model()
    assert design_model(lh, EditParams(design_resolution=32)).grid.shape == (32, 7, 32)


@pytest.mark.parametrize("design", [0, 16])
def test_the_blend_window_moves_the_centres_in_their_own_cells(design):
    """§5.1's centres carried back one frame along a uniform 0.5 m/s flow move 0.5 dt metres: in design
    cells on a design grid (θ's), in the simulation's on its own."""
    from liquidctl.propagate import advect_centres

    _, model, x = tank(2, 32)
    h = design_model(model, EditParams(design_resolution=design)).grid.dx
    theta = torch.zeros(3, 6, dtype=torch.float64)
    theta[:, :2] = torch.tensor([[0.3, 0.2], [0.5, 0.3], [0.7, 0.1]], dtype=torch.float64) / h
    v = torch.zeros_like(x)
    v[:, 0] = 0.5
    moved = advect_centres(model, theta, x, v, 0.1, h)
    assert torch.allclose((moved - theta)[:, 0] * h, torch.full((3,), -0.05, dtype=torch.float64), atol=1e-6)
    assert torch.equal(moved[:, 1:], theta[:, 1:])


def test_a_strokes_memory_is_counted_in_design_cells(monkeypatch):
    """The stroke's control samples are one a design cell: its memory check counts those, so a stroke
    refused on the simulation's grid fits on a coarser design grid."""
    import sim.limits
    from liquidctl.session import SessionError, parse_session

    _, model, _ = tank(2, 32)                          # 1 m, 32 cells
    pts = [[0.2, 0.5], [0.8, 0.5]]                     # 0.6 m: ~21 samples at 32 cells, ~12 at 16
    monkeypatch.setattr(sim.limits, "machine_memory", lambda: 32 * 16 ** 2)
    edit = {"frame": 0, "kind": "stroke", "target": "free_surface", "points": pts}
    with pytest.raises(SessionError) as err:
        parse_session({"version": 1, "edits": [edit]}, "s", model, 2)
    assert err.value.where == "edits[0].points" and "a stroke of ~21.2 samples" in err.value.message
    ok = parse_session({"version": 1, "edits": [{**edit, "params": {"design_resolution": 10}}]}, "s", model, 2)
    assert ok.edits[0].params.design_resolution == 10


def test_design_set_has_the_simulations_density_on_the_design_grid():
    """One particle per fine cell of a 2D tank at 4 a cell (64 cells) is 4 per cell of the 32-cell design grid."""
    _, model, x = tank(2, 64)
    d = design_model(model, EditParams(design_resolution=32))
    xd = design_set(model, d, x)
    liquid_cells = 32 * round(0.4 * 32)
    assert abs(len(xd) / (4 * liquid_cells) - 1) < 0.03, (len(xd), liquid_cells)
    assert design_set(model, model, x) is x


def test_a_stroke_designed_at_the_coarse_grid_deforms_a_finer_frame_alike():
    """The same world stroke on a 2D tank: at 64 cells designed on the 32-cell grid, the surface is the
    32-cell design's to a tenth of a coarse cell; designed on the 64-cell grid itself, its bases reach half
    as far in metres and the surface differs by most of a cell."""
    _, m32, x32 = tank(2, 32)
    _, m64, x64 = tank(2, 64)
    h = m32.grid.dx
    pts = bump(h, 5.0)

    def designed(model, x, params):
        d, frame = design_frame(model, x, params)
        return edit_keyframe(model, x, [stroke(pts.double() / d.grid.dx, "free_surface")], params, frame=frame)

    ref = designed(m32, x32, EditParams())
    coarse = designed(m64, x64, EditParams(design_resolution=32))
    own = designed(m64, x64, EditParams())
    assert coarse.theta.shape == ref.theta.shape and coarse.x.shape == x64.shape

    def phi(x):
        return redistance(particle_levelset(m32.grid, x.float()), h, 8)

    p_ref = phi(ref.x)
    band = p_ref.abs() < 3 * h
    gap_coarse = float((phi(coarse.x) - p_ref)[band].abs().mean()) / h
    gap_own = float((phi(own.x) - p_ref)[band].abs().mean()) / h
    assert gap_coarse < 0.25 and gap_own > 2 * gap_coarse, (gap_coarse, gap_own)
    assert float(nearest(pts, coarse.x).mean()) / h < 0.5                     # the surface reaches the stroke
    assert abs(coarse.report["volume_change"]) < 0.01


def test_a_design_grid_edit_replays_bit_for_bit(tank_seq, tmp_path):  # noqa: F811
    sess = write(tmp_path, {"version": 1, "edits": [{**STROKE, "params": {"design_resolution": 16}}]})
    rc, out, err = cli("edit", tank_seq, sess, "--out", tmp_path / "ed", "--keyframe-only")
    assert rc == 0, err
    saved = json.loads((tmp_path / "ed" / "session.json").read_text())["edits"][0]
    assert saved["params"]["design_resolution"] == 16 and len(saved["solution"]["theta"]) > 0
    rep = json.loads((tmp_path / "ed" / "report.json").read_text())["edits"][0]
    assert rep["design_grid"] == "16x16" and f"on the 16x16 design grid ({rep['design_particles']} particles)" in out
    rc, out, err = cli("edit", tank_seq, tmp_path / "ed" / "session.json", "--out", tmp_path / "re", "--keyframe-only")
    assert rc == 0 and "replayed from its stored solution" in out, err
    a, b = Sequence.open(tmp_path / "ed"), Sequence.open(tmp_path / "re")
    assert (a.read_frame(2)["x"] == b.read_frame(2)["x"]).all()
    assert (a.read_frame(2)["x"] != Sequence.open(tank_seq).read_frame(2)["x"]).any()


@pytest.mark.parametrize("value, needle", [(32, "below the sequence's 32 cells"), (40, "below the sequence's"),
                                           (2, "design grid; every axis needs at least 4"),
                                           (8.5, "must be an integer"), (-1, "must be an integer")])
def test_a_bad_design_resolution_is_exit_2_in_one_line(tank_seq, tmp_path, value, needle):  # noqa: F811
    sess = write(tmp_path, {"version": 1, "edits": [{**STROKE, "params": {"design_resolution": value}}]})
    rc, _, err = cli("edit", tank_seq, sess, "--out", tmp_path / "o", "--keyframe-only")
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and "edits[0].params.design_resolution" in lines[0] and needle in lines[0], err
    assert not (tmp_path / "o").exists()


def test_a_stored_solutions_design_resolution_is_checked(tank_seq, tmp_path):  # noqa: F811
    """A solution's params replace the edit's for the replay: its design grid is validated as well."""
    theta = [[8.0, 8.0, 0.0, 0.0, 0.0, 0.3]]            # 2D: centre, curl, wind, fade
    sess = write(tmp_path, {"version": 1, "edits": [{**STROKE, "solution": {
        "theta": theta, "params": {"design_resolution": 40}}}]})
    rc, _, err = cli("edit", tank_seq, sess, "--out", tmp_path / "o", "--keyframe-only")
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and "edits[0].solution.params.design_resolution" in lines[0], err
    assert not (tmp_path / "o").exists()


def test_the_editor_refuses_a_bad_design_grid_in_one_line():
    from gui.actions import GuiInputError, prepare

    _, model, x = tank(2, 32)
    with pytest.raises(GuiInputError, match=r"^params.design_resolution: must be below the sequence's 32 cells"):
        prepare(model, x.numpy(), design_resolution=32)
    assert prepare(model, x.numpy(), design_resolution=16).design.grid.shape == (16, 16)
