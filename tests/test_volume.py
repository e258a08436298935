"""The volume correction (sim/density.py): exact answers on tiny grids, and long dam breaks that keep their volume.

Without the correction the long runs below fail (measured, 2026-12-15): the 2D
dam break at 128×64 ends 8 s at 0.78 of its occupied cells and 0.76 of its
level-set area, bulk cells at 5.15 particles (seeded 4); the 3D one at
48×24×24 at 0.92 of its occupied cells and 0.88 of its level-set volume.
"""
import pytest
import torch

from sim.density import SURFACE_WEIGHT, cap_shift, density_displacement, density_error, density_ratio
from sim.flip import Params, advance_to
from sim.grid import Grid
from sim.levelset import particle_levelset, redistance, volume
from sim.pressure import PoissonSystem
from sim.scene import SceneError, load_scene, parse_scene, seed_particles


# ------------------------------------------------------------------ tiny grids
def block(shape, lo, hi):
    """A level set (*shape) that is −dx/2 inside the index box [lo, hi) and +dx/2 outside (dx = 1)."""
    inside = torch.zeros(shape, dtype=torch.bool)
    inside[tuple(slice(a, b) for a, b in zip(lo, hi))] = True
    return torch.where(inside, -0.5, 0.5), inside


def test_density_error_is_signed_in_the_bulk_and_clamped_next_to_air():
    phi, fluid = block((6, 6), (0, 0), (6, 3))          # bottom half full, walls on three sides
    solid = torch.zeros_like(fluid)
    ratio = torch.full((6, 6), 0.5)
    ratio[2, 1] = 1.5                                  # an over-dense bulk cell
    ratio[3, 2] = 1.25                                 # an over-dense surface cell (air above)
    e = density_error(ratio, fluid, solid, relax=0.5)
    assert e[2, 1] == pytest.approx(0.25)              # 0.5 · (1.5 − 1)
    assert e[3, 2] == pytest.approx(0.5 * 0.25 * SURFACE_WEIGHT)
    assert e[1, 1] == pytest.approx(-0.25)             # under-dense bulk: pulled together
    assert e[1, 2] == 0                                # under-dense surface cell: left alone
    assert bool((e[:, 3:] == 0).all())                 # air cells carry nothing
    assert e[0, 0] == pytest.approx(-0.25)             # a corner at the walls is bulk, not surface


def test_density_ratio_of_seeded_particles_is_one_in_the_bulk():
    scene = load_scene("tank2d")
    s = seed_particles(scene)
    phi, w = particle_levelset(scene.grid, s.x, kernel="linear", return_weights=True)
    r = density_ratio(w, scene.particles_per_cell)
    assert float(r[4:28, 2:10].mean()) == pytest.approx(1.0, abs=0.02)


def test_displacement_has_the_divergence_asked_for():
    """Σ over a cell's faces of the outward displacement = dx·e: the discrete ∇·d = e, on the ghost-fluid matrix."""
    dx = 0.1
    g = Grid((8, 8), dx)
    phi, fluid = block((8, 8), (0, 0), (8, 5))
    phi = phi * dx
    system = PoissonSystem(g, phi, torch.zeros_like(fluid))
    e = torch.zeros(8, 8)
    e[3, 2] = 0.2
    e[5, 1] = -0.1
    d, iters = density_displacement(g, system, e, tol=1e-7, max_iter=200)
    assert iters > 0
    out = (d[0][1:] - d[0][:-1]) + (d[1][:, 1:] - d[1][:, :-1])
    assert torch.allclose(out[fluid], dx * e[fluid], atol=1e-6)
    assert bool((d[0][0] == 0).all() and (d[0][-1] == 0).all() and (d[1][:, 0] == 0).all())   # walls hold
    assert float(d[0][4, 2]) > 0 and float(d[0][3, 2]) < 0          # pushed away from the over-dense cell


def test_no_error_means_no_displacement():
    g = Grid((6, 6), 1.0)
    phi, fluid = block((6, 6), (0, 0), (6, 3))
    d, iters = density_displacement(g, PoissonSystem(g, phi, torch.zeros_like(fluid)), torch.zeros(6, 6), 1e-2, 50)
    assert iters == 0 and all(bool((da == 0).all()) for da in d)


def test_cap_shift_keeps_direction_and_short_shifts_in_place():
    d = torch.tensor([[3.0, 4.0], [0.1, 0.0], [0.0, 0.0]])
    c = cap_shift(d, 1.0)
    assert c is d                                       # in place: a paper grid's N×d temporaries are large
    assert torch.allclose(c[0], torch.tensor([0.6, 0.8]))
    assert torch.equal(c[1:], torch.tensor([[0.1, 0.0], [0.0, 0.0]]))


def test_cap_shift_is_the_formula_bit_for_bit():
    g = torch.Generator().manual_seed(3)
    d = torch.randn(20_000, 3, generator=g) * torch.logspace(-7, -3, 20_000)[:, None]
    for limit in (1e-4, 3.7e-5, 0.3 * 0.02):
        want = d * (limit / d.norm(dim=1, keepdim=True).clamp_min(limit)).clamp_max(1.0)
        assert torch.equal(cap_shift(d.clone(), limit), want)


def test_scene_switch():
    raw = {"dim": 2, "size": [1.0, 1.0], "resolution": 8, "fps": 30, "frames": 1,
           "liquid": [{"box": {"min": [0.0, 0.0], "max": [1.0, 0.5]}}]}
    assert parse_scene(raw, "t").params.volume_correction is True
    assert parse_scene({**raw, "volume_correction": False}, "t").params.volume_correction is False
    assert parse_scene({**raw, "particles_per_cell": 9}, "t").params.rest_particles_per_cell() == 9
    with pytest.raises(SceneError, match="volume_correction"):
        parse_scene({**raw, "volume_correction": 1}, "t")
    assert Params().rest_particles_per_cell() == 4 and Params(gravity=(0, -9.81, 0)).rest_particles_per_cell() == 8


# ------------------------------------------------------------------ long runs
def occupancy(grid, x):
    """Particles per cell (*shape) and the bulk: occupied cells whose 3^d neighbours are all occupied (or walls)."""
    idx = (x / grid.dx).long()
    flat = torch.zeros(x.shape[0], dtype=torch.long)
    for a in range(grid.dim):
        flat = flat * grid.shape[a] + idx[:, a].clamp(0, grid.shape[a] - 1)
    n = 1
    for s in grid.shape:
        n *= s
    count = torch.bincount(flat, minlength=n).view(grid.shape)
    occ = (count > 0).float()[None, None]
    occ = torch.nn.functional.pad(occ, (1, 1) * grid.dim, value=1.0)
    conv = torch.nn.functional.conv2d if grid.dim == 2 else torch.nn.functional.conv3d
    bulk = conv(occ, torch.ones((1, 1) + (3,) * grid.dim))[0, 0] > 3 ** grid.dim - 0.5
    return count, bulk


def liquid_volume(grid, x):
    return volume(redistance(particle_levelset(grid, x), grid.dx, 6), grid.dx)


@pytest.mark.parametrize("name,res", [("dam2d", 128), ("dam3d", 48)])
def test_long_dam_break_keeps_its_volume(name, res, device, one_thread):
    """8 s, 240 frames. At the end: occupied cells and level-set volume within 3 % of the start. Every second:
    bulk cells within 10 % of the seeded particles per cell, and the level-set volume within 5 % (mid-shot the
    splash has sheets thinner than a cell, which the level set under-counts whether or not particles clump)."""
    scene = load_scene(name).with_resolution(res)
    model = scene.model(device)
    s = seed_particles(scene, device)
    ppc = scene.particles_per_cell
    count0, _ = occupancy(model.grid, s.x.cpu())
    occ0, vol0 = int((count0 > 0).sum()), liquid_volume(model.grid, s.x.cpu())
    fps = int(scene.fps)
    series = []
    for frame in range(1, 8 * fps + 1):                # frame by frame, as `liquidctl simulate` runs it
        s, _ = advance_to(s, model, frame / scene.fps)
        if frame % fps == 0:
            x = s.x.cpu()
            count, bulk = occupancy(model.grid, x)
            series.append((frame // fps, int((count > 0).sum()) / occ0, liquid_volume(model.grid, x) / vol0,
                           float(count[bulk].float().mean())))
    report = "; ".join(f"t={t} s: cells {o:.3f}, volume {v:.3f}, bulk {b:.2f}/cell" for t, o, v, b in series)
    print(f"{name} {res}: {report}")
    assert all(abs(b - ppc) < 0.1 * ppc for *_, b in series), report
    assert all(abs(v - 1) < 0.05 for _, _, v, _ in series), report
    _, occ, vol, _ = series[-1]
    # the 3D shot ends at 0.988 here and at 0.979 with torch's unvectorised kernels (other rounding);
    # the 2D shot's occupied cells end at 1.017 and, after a one-ulp change of the interpolation's
    # coordinate arithmetic, 1.020 (a splash spreads particles over more cells; 1.03 mid-shot)
    assert abs(occ - 1) < 0.03 and abs(vol - 1) < 0.03, report
