import math
import sys
from pathlib import Path

import pytest
import torch

from sim import native
from sim.grid import Grid
from sim.levelset import FAR, dilate, erode, fill_enclosed_air, opening, particle_levelset, redistance, volume
from sim.transfer import quadratic_stencil, splat, stencil

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from baselines import dense_redistance, levelset_finish  # noqa: E402


def test_redistance_restores_plane_distance_exactly():
    g = Grid((16, 20), 0.1)
    c = g.cell_centers(dtype=torch.float64)
    exact = c[..., 1] - 0.93
    d = redistance(7.0 * exact, g.dx)                    # same zero set, wrong slope
    assert torch.allclose(d, exact, atol=1e-9)


@pytest.mark.parametrize("shape", [(40,), (31, 27), (19, 23, 17)])
@pytest.mark.parametrize("iterations", [0, 1, 3, 8, None])
def test_redistance_visits_the_changing_cells_only_bit_for_bit(shape, iterations):
    # blobs, a thin sheet and noise: the sweeps on the cells that can change give the sweeps over every cell
    g = torch.Generator().manual_seed(len(shape) * 10 + (iterations or 0))
    for dtype in (torch.float32, torch.float64):
        c = torch.stack(torch.meshgrid(*[torch.linspace(0, 1, n, dtype=dtype) for n in shape], indexing="ij"), -1)
        phi = (c - 0.3).norm(dim=-1) - 0.2
        phi = torch.minimum(phi, (c[..., 0] - 0.8).abs() - 0.02)            # a sheet thinner than a cell
        phi = phi + 0.02 * torch.randn(shape, generator=g, dtype=dtype)
        phi[tuple(torch.randint(0, n, (3,), generator=g) for n in shape)] = 0.0
        got, ref = redistance(phi, 0.05, iterations), dense_redistance(phi, 0.05, iterations)
        assert torch.equal(got, ref) and torch.equal(got.signbit(), ref.signbit())
        swept = (got.abs() < FAR * 0.05) & (dense_redistance(phi, 0.05, 0).abs() >= FAR * 0.05)
        assert (iterations == 0) != bool(swept.any())           # the sweeps reached cells off the interface


def test_redistance_of_circle_is_within_a_fraction_of_a_cell():
    g = Grid((40, 40), 0.025)
    c = g.cell_centers(dtype=torch.float64)
    exact = (c - 0.5).norm(dim=-1) - 0.3
    d = redistance(exact ** 3 + exact, g.dx)
    band = exact.abs() < 4 * g.dx                        # first-order scheme: error grows with distance
    assert (d - exact)[band].abs().max() < 0.25 * g.dx
    assert (d - exact).abs().max() < 1.0 * g.dx


def test_erode_dilate_shift_the_surface_by_whole_cells():
    g = Grid((40, 40), 0.025)
    c = g.cell_centers(dtype=torch.float64)
    phi = (c - 0.5).norm(dim=-1) - 0.3
    band = phi.abs() < 6 * g.dx
    assert (erode(phi, g.dx, 3) - (phi + 3 * g.dx))[band].abs().max() < 0.3 * g.dx
    assert (dilate(phi, g.dx, 2) - (phi - 2 * g.dx))[band].abs().max() < 0.3 * g.dx


def test_opening_removes_splash_and_keeps_body():
    g = Grid((48, 48), 1 / 48)
    c = g.cell_centers(dtype=torch.float64)
    body = c[..., 1] - 0.4
    drop = (c - torch.tensor([0.5, 0.8], dtype=torch.float64)).norm(dim=-1) - 1.5 * g.dx
    phi = redistance(torch.minimum(body, drop), g.dx)
    o = opening(phi, g.dx, 3)
    assert o[24, 38] > 0                                  # the small drop is gone
    assert o[24, 10] < 0 and abs(volume(o, g.dx) - volume(redistance(body, g.dx), g.dx)) < 2 * g.dx


def test_volume_of_box_level_set():
    g = Grid((10, 10, 10), 0.1)
    c = g.cell_centers(dtype=torch.float64)
    phi = c[..., 1] - 0.37                                # liquid below y = 0.37
    assert math.isclose(volume(phi, g.dx), 0.37, rel_tol=1e-9)


def test_particle_levelset_zero_crossing_near_particle_boundary():
    g = Grid((16, 16), 1 / 16)
    n = 2 * 16
    s = (torch.arange(n, dtype=torch.float64) + 0.5) / n
    xs, ys = torch.meshgrid(s, s[: n // 2], indexing="ij")          # fills y < 0.5 at 4 per cell
    x = torch.stack([xs.reshape(-1), ys.reshape(-1)], -1)
    phi = particle_levelset(g, x)
    col = phi[8]
    k = int((col < 0).sum()) - 1                                    # last liquid cell
    y0 = (k + 0.5) / 16
    y1 = (k + 1.5) / 16
    surface = y0 + (y1 - y0) * col[k] / (col[k] - col[k + 1])
    assert abs(float(surface) - 0.5) < 0.15 / 16
    assert math.isclose(volume(redistance(phi, g.dx), g.dx), 0.5, rel_tol=0.02)


def test_fill_enclosed_air_fills_one_cell_holes_that_hold_particles_only():
    """Exact on a 7×4 grid (liquid below y = 3, air above): an air cell enclosed by liquid and the floor with
    particles in it becomes liquid; one with no particles, one next to the open air and one next to a solid
    (solid is not liquid: the cell keeps an air face... no — a solid face is closed) are handled as stated."""
    phi = torch.full((7, 4), -0.5)
    phi[:, 3] = 0.5                                   # open air on top
    w = torch.ones(7, 4)
    solid = torch.zeros(7, 4, dtype=torch.bool)
    phi[1, 0] = 0.2                                   # on the floor, enclosed, holds particles: a hole
    phi[3, 1] = 0.3
    w[3, 1] = 0.0                                     # enclosed but empty: a real void, kept
    phi[2, 2] = 0.1                                   # touches the open air above: kept
    solid[6, 0] = True
    phi[6, 1] = 0.25                                  # between the solid, the wall and liquid: a hole
    out = fill_enclosed_air(phi, w, solid)
    assert out[1, 0] == -0.2 and out[6, 1] == -0.25
    assert out[3, 1] == 0.3 and out[2, 2] == 0.1
    assert torch.equal(out[:, 3], phi[:, 3])           # the open air stays air
    changed = out != phi
    assert int(changed.sum()) == 2


def test_fill_enclosed_air_makes_a_full_cell_liquid_even_next_to_air():
    """Exact on a 5×4 grid: an air cell in the floor's corner that touches the open air becomes liquid once its
    weight sum reaches ``full`` (a whole cell's worth of particles: the corner sink of tests/test_volume.py);
    one just under it stays air, and so does a full solid cell."""
    phi = torch.full((5, 4), -0.5)
    phi[:, 2:] = 0.5                                  # open air above y = 2
    phi[0, 0] = phi[0, 1] = 0.3                       # the corner column reads as air, touching the air above
    w = torch.full((5, 4), 8.0)
    w[:, 2:] = 0.0
    w[0, 0], w[0, 1] = 40.0, 7.9
    solid = torch.zeros(5, 4, dtype=torch.bool)
    solid[4, 0] = True
    phi[4, 0] = 0.2
    assert torch.equal(fill_enclosed_air(phi, w, solid), phi)          # without ``full``: all touch air, kept
    out = fill_enclosed_air(phi, w, solid, full=8.0)
    assert out[0, 0] == -0.3 and out[0, 1] == 0.3 and out[4, 0] == 0.2
    assert int((out != phi).sum()) == 1


@pytest.mark.parametrize("shape", [(30,), (17, 23), (9, 14, 11)])
@pytest.mark.parametrize("full", [None, 3.0, 0.0, -1.0])
def test_fill_enclosed_air_compiled_is_the_eager_one_bit_for_bit(shape, full):
    # random liquid, air, solid and weights, with NaN and signed zeros among phi: every case of the rule
    g = torch.Generator().manual_seed(11)
    phi = torch.randn(shape, generator=g, dtype=torch.float64)
    phi[torch.rand(shape, generator=g) < 0.05] = float("nan")
    phi[torch.rand(shape, generator=g) < 0.05] = 0.0
    phi[torch.rand(shape, generator=g) < 0.05] = -0.0
    w = torch.rand(shape, generator=g, dtype=torch.float64) * 5 * (torch.rand(shape, generator=g) < 0.7)
    solid = torch.rand(shape, generator=g) < 0.15
    for dtype in (torch.float32, torch.float64):
        fast = fill_enclosed_air(phi.to(dtype), w.to(dtype), solid, full)
        with native.disabled():
            ref = fill_enclosed_air(phi.to(dtype), w.to(dtype), solid, full)
        assert torch.equal(fast.isnan(), ref.isnan()) and torch.equal(fast.nan_to_num(), ref.nan_to_num())
        assert torch.equal(fast.signbit(), ref.signbit())
        changed = (fast != phi.to(dtype)) & ~phi.isnan()
        assert bool(changed.any()) and (full != 3.0 or bool((changed & (w.to(dtype) >= 3.0)).any()))


@pytest.mark.parametrize("shape", [(21, 17, 13), (23, 19)])
@pytest.mark.parametrize("compiled", [True, False])
def test_particle_levelset_is_the_whole_lattice_formula_bit_for_bit(shape, compiled):
    # the level set takes |c − x̄| − r on the cells particles reach only; the same operations over every cell
    # (as before session 28) give the same bits, on the compiled splat's sums and on the eager one's
    g = Grid(shape, 0.05)
    d, off = len(shape), [0.5] * len(shape)
    gen = torch.Generator().manual_seed(4)
    for dtype in (torch.float32, torch.float64):
        x = (torch.rand(3000, d, generator=gen, dtype=dtype) * 0.6 + 0.1) * torch.tensor(shape, dtype=dtype) * g.dx
        for kernel, radius in (("quadratic", 0.5), ("linear", 0.38)):
            if compiled:
                sums = native.splat(x, x, g.dx, off, g.shape, quadratic=kernel == "quadratic")
                wsum, mean = sums[-1], torch.movedim(sums[:-1], 0, -1)
                phi, w = particle_levelset(g, x, kernel=kernel, return_weights=True)
            else:
                st = (quadratic_stencil if kernel == "quadratic" else stencil)(x, g.dx, g.shape, off)
                wsum, mean = splat(st, None), torch.stack([splat(st, x[:, a]) for a in range(d)], dim=-1)
                with native.disabled():
                    phi, w = particle_levelset(g, x, kernel=kernel, return_weights=True)
            assert torch.equal(phi, levelset_finish(g, wsum, mean, radius)) and torch.equal(w, wsum)
            assert 0 < int((phi < FAR * g.dx).sum()) < phi.numel()


@pytest.mark.parametrize("compiled", [True, False])
def test_particle_levelset_on_a_box_is_the_grid_s_on_that_box(compiled, monkeypatch):
    """The box's cells alone (the guided re-simulation's shape term): the whole grid's values there,
    bit for bit with the compiled splat and to rounding with the eager one, particles off the box
    included (the kernel gives them no weight there), also where the box touches the domain's walls;
    with the tent kernel (a sub-step's window) for particles inside the box."""
    from sim import native

    if not compiled:
        monkeypatch.setattr(native, "usable", lambda t: False)
    grid = Grid((30, 24, 20), 0.01)
    x = torch.rand(20000, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0)) \
        * torch.tensor([0.3, 0.12, 0.2], dtype=torch.float64)
    for box in [(slice(5, 17), slice(3, 14), slice(0, 20)), (slice(0, 30), slice(8, 16), slice(19, 20))]:
        got, want = particle_levelset(grid, x, box=box), particle_levelset(grid, x)[box]
        assert got.shape == want.shape
        assert torch.equal(got, want) if compiled and native.usable(x) else torch.allclose(got, want, atol=1e-12)
        assert (want < 0).any() and (want >= FAR * grid.dx).any()        # liquid, and cells no particle reaches
    # the tent (the simulator's level set, on a sub-step's window): the particles more than a cell inside
    # the box, which touches the walls at x = 0 and z = 0.2
    lo, hi = torch.tensor([0.0, 0.05, 0.1], dtype=torch.float64), torch.tensor([0.2, 0.1, 0.2], dtype=torch.float64)
    inner = x[((x >= lo) & (x <= hi)).all(1)]
    box = (slice(0, 23), slice(3, 13), slice(8, 20))
    got, wg = particle_levelset(grid, inner, kernel="linear", box=box, return_weights=True)
    want, ww = (f[box] for f in particle_levelset(grid, inner, kernel="linear", return_weights=True))
    assert (want < 0).any() and (want >= FAR * grid.dx).any()
    if compiled and native.usable(x):
        assert torch.equal(got, want) and torch.equal(wg, ww)
    else:
        assert torch.allclose(got, want, atol=1e-12) and torch.allclose(wg, ww, atol=1e-12)


@pytest.mark.parametrize("compiled", [True, False])
def test_band_levelset_is_the_whole_grid_s_bit_for_bit(compiled, monkeypatch):
    """The banded distance on the particles' box and FAR elsewhere: the very field the whole grid's
    sweeps give, in 2D and 3D, on a wall and away from them, for the bands the editor uses (4, 8)."""
    from sim import native
    from sim.levelset import band_levelset, redistance
    from sim.window import liquid_window

    if not compiled:
        monkeypatch.setattr(native, "usable", lambda *t: False)
    g = torch.Generator().manual_seed(0)
    for shape, lo, hi in [((60, 30, 30), [0.0, 0.1, 0.05], [0.15, 0.2, 0.2]), ((80, 40), [0.3, 0.0], [0.4, 0.12]),
                          ((60, 50, 40), [0.25, 0.2, 0.1], [0.3, 0.26, 0.15])]:
        grid = Grid(shape, 0.01)
        lo, hi = torch.tensor(lo, dtype=torch.float64), torch.tensor(hi, dtype=torch.float64)
        x = lo + torch.rand(5000, len(shape), generator=g, dtype=torch.float64) * (hi - lo)
        for band in (4, 8):
            assert liquid_window(grid, x, band + 3, align=1) is not None
            got = band_levelset(grid, x, band)
            want = redistance(particle_levelset(grid, x), grid.dx, band)
            assert (got < 0).any()
            assert torch.equal(got, want) if compiled else torch.allclose(got, want, atol=1e-12)
        none = x[:0]                     # no liquid: far outside everywhere (the eager splat cannot take none)
        assert torch.equal(band_levelset(grid, none, 4), torch.full(shape, FAR * grid.dx, dtype=x.dtype))
        if compiled:
            assert torch.equal(band_levelset(grid, none, 4), redistance(particle_levelset(grid, none), grid.dx, 4))
