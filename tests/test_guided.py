"""The guided re-simulation of §5.2 stays local: a null edit reproduces the parent, far liquid keeps
the parent's motion, and the keyframe realises the designed change."""
import sys
from pathlib import Path

import pytest
import torch

from liquidctl.edit import edit_sequence, sequence_model
from liquidctl.guided import BAND, GhostForce, levelset, make_target, resimulate_window, support_weight
from liquidctl.locality import far_displacement, realised_change
from liquidctl.session import parse_session
from liquidctl.simulate import simulate
from sim.scene import load_scene, seed_particles
from sim.sequence import Sequence

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from locality_bench import K, drag_session, surge  # noqa: E402


def reader(seq):
    def read(k):
        f = seq.read_frame(k)
        return torch.from_numpy(f["x"]), torch.from_numpy(f["v"])
    return read


def test_support_weight_is_one_near_the_points_and_fades_to_zero():
    _, model = sequence_model_for("tank2d", 16)
    h = model.grid.dx
    w = support_weight(model, torch.tensor([[8.5 * h, 8.5 * h]]), margin=2, fade=2)
    assert w[8, 8] == 1 and w[10, 8] == 1 and w[8, 6] == 1 and w[10, 10] == 1      # within the margin
    assert 0 < w[11, 8] < w[10, 8] and 0 < w[12, 8] < w[11, 8]                      # fading
    assert w[13, 8] == 0 and w[3, 8] == 0 and float(w.sum()) < 9 * 9                # nothing past margin + fade
    assert float(support_weight(model, torch.zeros(0, 2)).abs().sum()) == 0


def test_shape_force_is_bounded_where_the_target_lies_past_the_band():
    """A target surface 20 cells above the simulated one (a block of the tank lifted): past the band the
    level sets read ±FAR cells, so the gap is clamped to the band and the pull stays what it is at its
    edge, 2·C_shape·BAND cells at most (unclamped: 125 times that here)."""
    scene, model = sequence_model_for("tank2d", 128)          # 51 cells of water
    st = seed_particles(scene)
    h = model.grid.dx
    lifted = st.x.clone()
    block = (lifted[:, 0] > 0.3) & (lifted[:, 0] < 0.7)
    lifted[block, 1] += 20 * h
    target, _ = make_target(model, st.x, st.v, lifted, torch.zeros_like(st.x), 30.0)
    force = GhostForce(target, target, 0.0, 1 / 30)
    f, _ = force.box_force(st, model, 1.0, 1e-3)
    bound = 2 * force.c_shape * BAND * h
    assert torch.isfinite(f).all()
    assert float(f.norm(dim=-1).max()) <= bound * (1 + 1e-6)
    assert float(f[..., 1].max()) > 0.5 * bound                  # and it does pull, up toward the block


def sequence_model_for(name, resolution):
    scene = load_scene(name).with_resolution(resolution)
    return scene, scene.model()


@pytest.mark.parametrize("name,resolution", [("dam3d", 24), ("drop3d", 16)])
def test_null_edit_reproduces_the_parent(tmp_path, name, resolution):
    """Targets equal to the parent's frames leave the parent's motion: with the support found from the
    blend (empty here, so only the velocity term acts) and with every particle put in the support
    (``moved`` < 0: the shape term runs on the whole main body)."""
    seq = simulate(load_scene(name).with_resolution(resolution).with_frames(12), tmp_path / "p")
    _, model = sequence_model(seq)
    read = reader(seq)
    h, fps = model.grid.dx, float(seq.manifest["fps"])
    for moved, start in ((0.1, 0), (-1.0, 6)):
        targets = {j: read(j)[0] for j in range(start + 1, 12)}
        got = {}
        resimulate_window(model, read, targets, start, 11, fps, write=lambda j, st, _stats: got.__setitem__(j, st.x),
                          moved=moved)
        dist = [float((got[j] - targets[j]).norm(dim=1).mean()) / h for j in targets]
        assert max(dist) <= 0.1, (moved, dist)
        assert max(dist) > 0                        # the forces did run (a bit-exact copy would prove nothing)


@pytest.fixture(scope="module")
def dam(tmp_path_factory):
    """The dam break at resolution 32 and its keyframe-only edit (the designed change at frame K)."""
    tmp = tmp_path_factory.mktemp("loc")
    seq = simulate(load_scene("dam3d").with_resolution(32).with_frames(K + 2), tmp / "parent")
    _, model = sequence_model(seq)
    s = parse_session(drag_session(seq, model.grid.dx, 10), "test", model, seq.frames_written)
    edit_sequence(seq, s, tmp / "keyframe", "keyframe")
    return tmp, seq, model, torch.from_numpy(Sequence.open(tmp / "keyframe").read_frame(K)["x"])


@pytest.mark.parametrize("window", [10, None])
def test_full_edit_stays_local_and_realises_the_design(dam, window):
    """A 3-cell drag at frame 20 of a dam break: the far front climbs the far wall as in the parent."""
    tmp, seq, model, x_design = dam
    h = model.grid.dx
    s = parse_session(drag_session(seq, h, window), "test", model, seq.frames_written)
    rep = edit_sequence(seq, s, tmp / f"full-{window}", "full")["edits"][0]
    x_full = torch.from_numpy(Sequence.open(tmp / f"full-{window}").read_frame(K)["x"])
    x_par = torch.from_numpy(seq.read_frame(K)["x"])
    far = far_displacement(x_par, x_design, x_full, h)
    assert far["far_particles"] > 0.2 * len(x_par)
    assert far["mean"] <= 0.25, far
    assert abs(surge(x_full, 2.0, h) - surge(x_par, 2.0, h)) <= 1.0
    real = realised_change(levelset(model, x_par), levelset(model, x_design), levelset(model, x_full), h)
    assert real["moved_cells"] > 10 and real["parent_cells"] > 1
    assert rep["realised_fraction"] == pytest.approx(real["fraction"]) and rep["realised_fraction"] >= 0.9
    assert rep["guided_distance_to_keyframe"] < rep["parent_distance_to_keyframe"]
