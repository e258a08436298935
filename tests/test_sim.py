"""Property tests of the whole simulator on small grids."""
import pytest
import torch

from sim.flip import advance_to
from sim.levelset import particle_levelset, redistance, volume
from sim.scene import load_scene, seed_particles


def run(scene, frames, device="cpu"):
    model = scene.model(device)
    state = seed_particles(scene, device)
    yield 0, state, model
    for i in range(1, frames + 1):
        state, _ = advance_to(state, model, i / scene.fps)
        yield i, state, model


def liquid_volume(model, x):
    return volume(redistance(particle_levelset(model.grid, x), model.grid.dx, 6), model.grid.dx)


def surface_height(x, dx):
    """Mean height of the top particles (per column of width dx)."""
    cols = (x[:, 0] / dx).long()
    top = torch.zeros(int(cols.max()) + 1).scatter_reduce(0, cols, x[:, 1], "amax", include_self=False)
    return float(top.mean())


@pytest.mark.parametrize("name,res", [("tank2d", 32), ("tank3d", 16)])
def test_tank_at_rest_stays_at_rest(name, res, device):
    scene = load_scene(name).with_resolution(res)
    frames = int(2 * scene.fps)
    h0 = None
    for i, s, model in run(scene, frames, device):
        h = surface_height(s.x.cpu(), scene.dx)
        h0 = h if h0 is None else h0
        assert abs(h - h0) < 0.5 * scene.dx, f"frame {i}: surface drifted {h - h0:+.4f} m"
        assert float(s.v.norm(dim=1).mean()) < 0.02, f"frame {i}: mean speed {float(s.v.norm(dim=1).mean()):.3f}"


def test_dam_break_conserves_particles_and_volume_and_stays_out_of_solids(device):
    scene = load_scene("dam2d").with_resolution(64)
    n0 = v0 = None
    moved = 0.0
    for i, s, model in run(scene, int(2 * scene.fps), device):
        x = s.x
        assert bool((model.solids.sdf(x) >= 0).all()), f"frame {i}: particle inside a solid"
        n0 = n0 or x.shape[0]
        assert x.shape[0] == n0
        vol = liquid_volume(model, x)
        v0 = v0 or vol
        moved = max(moved, float(x[:, 0].max()))
        # the level set of a 64-cell splash: thin sheets under a cell wide lose up to 5 % of it here
        # (4.9 % measured, 5.3 % with other floating-point rounding); tests/test_volume.py measures the
        # volume on the particles' density over long shots
        assert abs(vol - v0) / v0 < 0.08, f"frame {i}: volume change {100 * (vol - v0) / v0:.1f}%"
    assert moved > 1.9                                   # the front reached the far wall


def test_drop_never_enters_the_post(device):
    scene = load_scene("drop3d").with_resolution(20)
    for i, s, model in run(scene, 15, device):
        assert bool((model.solids.sdf(s.x) >= 0).all()), f"frame {i}"
        assert bool((model.solids.obstacles_sdf(s.x) > 0).all())
    assert float(s.x[:, 1].max()) < 0.8                  # the drop fell


def test_rerun_is_bitwise_deterministic():
    scene = load_scene("dam2d").with_resolution(32)
    a = [s.x.clone() for _, s, _ in run(scene, 4)]
    b = [s.x.clone() for _, s, _ in run(scene, 4)]
    assert all(torch.equal(p, q) for p, q in zip(a, b))


def test_seeding_is_deterministic_and_fills_liquid():
    scene = load_scene("tank2d")
    s1, s2 = seed_particles(scene), seed_particles(scene)
    assert torch.equal(s1.x, s2.x)
    area = 1.0 * 0.4
    assert abs(s1.x.shape[0] - area / scene.dx ** 2 * scene.particles_per_cell) < 2 * scene.particles_per_cell * 32


def test_advance_stops_before_stepping_an_unstable_state():
    """A non-finite velocity, or one no frame's sub-steps can follow, stops the run in one message
    instead of a traceback (NaN into the sub-step count) or millions of sub-steps."""
    from dataclasses import replace
    from sim.flip import SimulationError
    scene = load_scene("tank2d").with_resolution(12)
    model, state = scene.model(), seed_particles(scene)
    for value, words in ((float("nan"), "no longer finite"), (1e5, "sub-steps")):
        v = state.v.clone()
        v[0, 0] = value
        with pytest.raises(SimulationError, match=words):
            advance_to(replace(state, v=v), model, 1 / scene.fps)
    ok, infos = advance_to(state, model, 1 / scene.fps, max_substeps=5)   # a calm tank needs few
    assert 0 < len(infos) <= 5


def test_cli_reports_an_unstable_run_in_one_line_and_keeps_its_frames(tmp_path, monkeypatch, capsys):
    import liquidctl.simulate as simulate_module
    from liquidctl.cli import main
    from sim.flip import SimulationError
    from sim.sequence import Sequence
    real = simulate_module.advance_to

    def unstable_at_frame_3(state, model, t_end, *a, **kw):
        if t_end > 2.5 / 30:
            raise SimulationError("at t = 0.0667 s the liquid's velocity is no longer finite: unstable")
        return real(state, model, t_end, *a, **kw)

    monkeypatch.setattr(simulate_module, "advance_to", unstable_at_frame_3)
    rc = main(["simulate", "tank2d", "--resolution", "12", "--frames", "6", "--out", str(tmp_path / "s")])
    err = capsys.readouterr().err
    assert rc == 1 and err.count("\n") == 1 and "no longer finite" in err and "Traceback" not in err
    assert Sequence.open(tmp_path / "s").frames_written == 3        # frames 0-2 kept, resumable
