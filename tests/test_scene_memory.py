"""A scene's memory estimate (sim/scene.py): bounded by the liquid it can hold, not by its grid, and
seeding in chunks (the same particles bit for bit, whatever the chunk)."""
import math

import pytest
import torch

from sim import limits
from sim.errors import SceneError
from sim.flip import advance_to
from sim.scene import (BASE_BYTES, CELL_BYTES, PARTICLE_BYTES, SEED_CHUNK_BYTES, load_scene, memory_estimate,
                       parse_scene, seed_particles)


@pytest.fixture(autouse=True)
def _one_thread(one_thread):
    yield


def scene2d(**kw):
    raw = {"dim": 2, "size": [1.0, 1.0], "resolution": 32, "fps": 30, "frames": 15,
           "liquid": [{"box": {"min": [0.0, 0.0], "max": [1.0, 0.125]}}]}
    raw.update(kw)
    return parse_scene(raw, "test")


def estimates(monkeypatch, raw):
    """(bytes, what) of each memory check the scene's parse makes."""
    seen = []
    import sim.scene
    monkeypatch.setattr(sim.scene, "memory_problem", lambda need, what="": seen.append((need, what)))
    parse_scene(raw, "test")
    return seen


@pytest.mark.parametrize("name,res", [("tank3d", 12), ("waterfall", 24), ("dam2d", 40)])
def test_seeding_in_chunks_is_the_same_bit_for_bit(name, res):
    sc = load_scene(name, resolution=res)
    whole = seed_particles(sc)
    small = seed_particles(sc, chunk_bytes=1)          # one cell a chunk
    some = seed_particles(sc, chunk_bytes=7 * sc.particles_per_cell * sc.dim * 80)
    for s in (small, some):
        assert torch.equal(s.x, whole.x)
        assert (s.id is None and whole.id is None) or torch.equal(s.id, whole.id)


def test_estimate_counts_the_liquid_not_the_grid(monkeypatch):
    """The liquid's cells (a quarter-cell band's worth rounds to whole cells by centre) set the particles;
    the grid alone is checked first."""
    raw = {"dim": 2, "size": [1.0, 1.0], "resolution": 32, "fps": 30, "frames": 15,
           "liquid": [{"box": {"min": [0.0, 0.0], "max": [1.0, 0.125]}}]}
    (grid_need, grid_what), (need, what) = estimates(monkeypatch, raw)
    cells, liquid = 32 * 32, 32 * 4
    assert grid_need == BASE_BYTES + CELL_BYTES * cells and "32x32 grid" in grid_what
    assert need == memory_estimate((32, 32), 4 * liquid) == grid_need + PARTICLE_BYTES * 4 * liquid + SEED_CHUNK_BYTES
    assert "up to ~512 particles" in what
    # a liquid overlapping another counts its cells once; cells inside a solid hold none
    raw["liquid"].append({"box": {"min": [0.0, 0.0], "max": [0.5, 0.25]}})
    raw["solid"] = [{"box": {"min": [0.75, 0.0], "max": [1.0, 1.0]}}]
    assert estimates(monkeypatch, raw)[1][0] == memory_estimate((32, 32), 4 * (24 * 4 + 16 * 4))


def test_estimate_adds_what_a_source_can_pour(monkeypatch):
    """A 2×4-cell source pouring sideways at 1 m/s for 0.25 s: its 8 cells, plus 1 · 0.25 / dx columns of
    its 4 rows (x) and nothing across (v_y = 0) = 8 + 32 cells, on top of the pool's 128."""
    src = {"box": {"min": [0.0, 0.5], "max": [0.0625, 0.625]}, "velocity": [1.0, 0.0], "start": 0.1, "end": 0.35}
    raw = {"dim": 2, "size": [1.0, 1.0], "resolution": 32, "fps": 30, "frames": 15,
           "liquid": [{"box": {"min": [0.0, 0.0], "max": [1.0, 0.125]}}], "source": [src]}
    assert estimates(monkeypatch, raw)[1][0] == memory_estimate((32, 32), 4 * (128 + 8 + 32))
    # ending after the shot: only the shot's 0.5 s counts (start 0.1 → 0.4 s · 32 = 12.8 columns)
    src["end"] = 10.0
    assert estimates(monkeypatch, raw)[1][0] == memory_estimate((32, 32), 4 * (128 + 8 + math.ceil(4 * 12.8)))
    # never more than the grid
    src.update(velocity=[100.0, 0.0], end=1e9)
    raw["frames"] = 1000
    assert estimates(monkeypatch, raw)[1][0] == memory_estimate((32, 32), 4 * 32 * 32)


def test_the_bound_holds_for_a_run_with_a_source():
    """Property: the particle count of the run never exceeds ppc × the bound."""
    sc = scene2d(source=[{"box": {"min": [0.0, 0.5], "max": [0.0625, 0.625]}, "velocity": [1.0, 0.0]}])
    from sim.scene import liquid_cells_bound
    c = sc.grid.cell_centers(dtype=torch.float64).reshape(-1, 2)
    liquid = (sc.liquids[0].sdf(c, sc.alpha) < 0).view(sc.shape)
    region = (sc.sources[0].sdf(c) < 0).view(sc.shape)
    bound = sc.particles_per_cell * liquid_cells_bound(sc, liquid, [region])
    s, model, most = seed_particles(sc), sc.model(), 0
    for i in range(1, sc.frames + 1):
        s, _ = advance_to(s, model, i / sc.fps)
        most = max(most, s.x.shape[0])
    assert 0.8 * bound < most <= bound


def test_refused_by_the_particles_it_would_hold(monkeypatch):
    """A grid that fits with a shallow pool is refused once the liquid fills it (field: resolution, or
    particles_per_cell when it is raised); the same grid's shallow pool passes."""
    monkeypatch.setattr(limits, "machine_memory", lambda: 2 * limits.GB)
    raw = {"dim": 3, "size": [1.0, 1.0, 1.0], "resolution": 100, "fps": 30, "frames": 1,
           "liquid": [{"box": {"min": [0.0, 0.0, 0.0], "max": [1.0, 0.02, 1.0]}}]}
    parse_scene(raw, "pool.toml")                      # 0.9 GB of grid + 160k particles
    raw["liquid"][0]["box"]["max"] = [1.0, 0.5, 1.0]   # 4M particles: 4 GB more
    with pytest.raises(SceneError) as e:
        parse_scene(raw, "pool.toml")
    assert e.value.fieldname == "resolution" and "up to ~4e+06 particles" in str(e.value)
    raw["liquid"][0]["box"]["max"] = [1.0, 0.1, 1.0]
    raw["particles_per_cell"] = 27
    with pytest.raises(SceneError) as e:
        parse_scene(raw, "pool.toml")
    assert e.value.fieldname == "particles_per_cell"
