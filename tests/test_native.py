"""The compiled transfers (sim/native.cpp) against the eager torch path they replace on the CPU."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from sim import native
from sim.extrapolate import extrapolate
from sim.grid import Grid
from sim.levelset import FAR, particle_levelset
from sim.scene import load_scene, seed_particles
from sim.transfer import face_offset, g2p, interpolate, p2g, splat, stencil

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from baselines import p2g_where  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
TOL = {torch.float32: 1e-5, torch.float64: 1e-13}     # relative to the largest value compared (or 1)


def test_the_kernels_are_built_here():
    # `make setup` installs g++ and ninja: on this project's machines the fast path must be the one tested
    assert native.module() is not None


def points(n, shape, dtype, dx, seed=0):
    """Points over the lattice's box and a cell beyond it on every side (the clamped border)."""
    g = torch.Generator().manual_seed(seed)
    hi = torch.tensor(shape, dtype=dtype) * dx
    return -dx + torch.rand((n, len(shape)), generator=g, dtype=dtype) * (hi + 2 * dx)


def close(a, b, dtype):
    scale = max(float(b.abs().max()), 1.0)
    return float((a - b).abs().max()) <= TOL[dtype] * scale


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("shape, offset", [((9, 7), (0.5, 0.0)), ((6, 5, 4), (0.0, 0.5, 0.5)),
                                           ((1, 5, 4), (0.5, 0.5, 0.5)), ((7, 1), (0.0, 0.5))])
def test_interpolation_matches_grid_sample(dtype, shape, offset):
    dx = 0.1
    fields = torch.randn((3,) + shape, generator=torch.Generator().manual_seed(1), dtype=dtype)
    x = points(500, shape, dtype, dx)
    fast = interpolate(fields, x, dx, offset)
    with native.disabled():
        ref = interpolate(fields, x, dx, offset)
    assert fast.shape == ref.shape == (3, 500)
    assert close(fast, ref, dtype)
    single = interpolate(fields[1], x, dx, offset)
    assert single.shape == (500,) and torch.equal(single, fast[1])


def test_interpolation_reads_an_exact_linear_field():
    # a linear field is reproduced exactly by multilinear interpolation inside the lattice
    dx = 0.25
    i, j, k = torch.meshgrid(*[torch.arange(n, dtype=torch.float64) for n in (5, 4, 6)], indexing="ij")
    field = 2 * i - 3 * j + 0.5 * k + 1
    x = torch.tensor([[0.3, 0.2, 0.9], [0.0, 0.0, 0.0], [1.0, 0.75, 1.25]], dtype=torch.float64)
    q = x / dx
    expect = 2 * q[:, 0] - 3 * q[:, 1] + 0.5 * q[:, 2] + 1
    assert torch.allclose(interpolate(field, x, dx, (0, 0, 0)), expect, atol=1e-12, rtol=0)


def test_a_nan_point_reads_the_first_sample_instead_of_memory_outside():
    field = torch.arange(24.0).reshape(2, 3, 4)
    x = torch.tensor([[float("nan"), 0.05, 0.05], [float("inf"), -float("inf"), 0.0]])
    out = interpolate(field, x, 0.1, (0.5, 0.5, 0.5))
    assert torch.equal(out, torch.tensor([field[0, 0, 0], field[1, 0, 0]]))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("shape, offset", [((9, 7), (0.5, 0.0)), ((6, 5, 4), (0.0, 0.5, 0.5))])
@pytest.mark.parametrize("channels", [0, 1, 3])
def test_splat_matches_the_eager_stencil(dtype, shape, offset, channels):
    dx = 0.1
    x = points(800, shape, dtype, dx, seed=2)
    values = torch.randn((800, channels), generator=torch.Generator().manual_seed(3), dtype=dtype)
    out = native.splat(x, values if channels else None, dx, offset, shape)
    assert out.shape == (channels + 1,) + shape
    st = stencil(x, dx, shape, offset)
    assert close(out[-1], splat(st, None), dtype)
    for c in range(channels):
        assert close(out[c], splat(st, values[:, c]), dtype)
    assert abs(float(out[-1].sum()) - 800) < 1e-3      # every particle's weights sum to one


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("shape", [(9, 7), (6, 5, 4)])
@pytest.mark.parametrize("channels", [0, 3, 5])
def test_quadratic_splat_matches_the_eager_stencil(dtype, shape, channels):
    from sim.transfer import quadratic_stencil
    dx = 0.1
    x = points(800, shape, dtype, dx, seed=5)        # a cell past every side: samples off the lattice weigh 0
    values = torch.randn((800, channels), generator=torch.Generator().manual_seed(6), dtype=dtype)
    out = native.splat(x, values if channels else None, dx, [0.5] * len(shape), shape, quadratic=True)
    assert out.shape == (channels + 1,) + shape
    st = quadratic_stencil(x, dx, shape, [0.5] * len(shape))
    assert close(out[-1], splat(st, None), dtype)
    for c in range(channels):
        assert close(out[c], splat(st, values[:, c]), dtype)
    inside = ((x > 1.5 * dx) & (x < torch.tensor(shape, dtype=dtype) * dx - 1.5 * dx)).all(1)
    # a particle whose support lies on the lattice puts exactly its unit weight there
    one = native.splat(x[inside], None, dx, [0.5] * len(shape), shape, quadratic=True)
    assert abs(float(one.sum()) - int(inside.sum())) < 1e-3


def test_quadratic_splat_is_the_same_on_any_number_of_threads_and_skips_nan_points():
    x = points(20_000, (17, 9, 11), torch.float32, 0.1, seed=7)
    x[:, 0] *= 0.3
    x[5] = float("nan")
    threads = torch.get_num_threads()
    try:
        outs = []
        for n in (1, 2, 3):
            torch.set_num_threads(n)
            outs.append(native.splat(x, x, 0.1, (0.5, 0.5, 0.5), (17, 9, 11), quadratic=True))
    finally:
        torch.set_num_threads(threads)
    assert all(torch.equal(outs[0], o) for o in outs[1:])
    assert bool(torch.isfinite(outs[0]).all())


@pytest.mark.parametrize("squeeze", [1.0, 0.2])
def test_splat_is_the_same_bit_for_bit_on_any_number_of_threads(squeeze):
    # squeeze 0.2: the particles fill a fifth of axis 0, as a dam break's do, and the threads' slabs
    # (equal shares of the particles, not of the planes) all lie in it
    x = points(20_000, (17, 9, 11), torch.float32, 0.1, seed=4)
    x[:, 0] *= squeeze
    v = torch.randn((20_000, 2), generator=torch.Generator().manual_seed(5))
    threads = torch.get_num_threads()
    try:
        outs = []
        for n in (1, 2, 3, 5):
            torch.set_num_threads(n)
            outs.append(native.splat(x, v, 0.1, (0.5, 0.5, 0.5), (17, 9, 11)))
    finally:
        torch.set_num_threads(threads)
    assert all(torch.equal(outs[0], o) for o in outs[1:])


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("shape", [(13,), (9, 6), (12, 7, 9)])
@pytest.mark.parametrize("layers", [1, 3, None])
def test_extrapolation_is_the_eager_one_bit_for_bit(dtype, shape, layers):
    g = torch.Generator().manual_seed(6)
    valid = torch.rand(shape, generator=g) < 0.08
    field = torch.randn((2,) + shape, generator=g, dtype=dtype)
    fast, grown = extrapolate(field, valid, layers)
    with native.disabled():
        ref, ref_grown = extrapolate(field, valid, layers)
    assert torch.equal(fast, ref) and torch.equal(grown, ref_grown)
    one, one_grown = extrapolate(field[0], valid, layers)
    assert torch.equal(one, ref[0]) and torch.equal(one_grown, ref_grown)
    single = field[0].clone()                       # one contiguous field in place, through its (1, *shape) view
    out, _ = extrapolate(single, valid, layers, in_place=True)
    assert out.data_ptr() == single.data_ptr() and torch.equal(single, ref[0])


@pytest.mark.parametrize("shape", [(40,), (23, 31), (14, 19, 26)])
@pytest.mark.parametrize("layers", [0, 2, 5])
def test_extrapolation_of_sparse_liquid_in_place_and_not(shape, layers):
    # a small blob and a lone sample in a large lattice, as at the paper's grids: most rows have no
    # valid sample near them, and the kernel zeroes those whole; the invalid samples hold NaN, which no
    # result may keep, and the in-place result must be the copying one bit for bit
    g = torch.Generator().manual_seed(3)
    valid = torch.zeros(shape, dtype=torch.bool)
    valid[tuple(slice(2, 5) for _ in shape)] = torch.rand((3,) * len(shape), generator=g) < 0.7
    valid[tuple(k - 2 for k in shape)] = True
    field = torch.randn((3,) + shape, generator=g, dtype=torch.float64).masked_fill_(~valid, float("nan"))
    with native.disabled():
        ref, ref_grown = extrapolate(field, valid, layers)
    assert not bool(ref.isnan().any()) and int(ref_grown.sum()) > int(valid.sum()) * (layers > 0)
    fast, grown = extrapolate(field, valid, layers)
    assert torch.equal(fast, ref) and torch.equal(grown, ref_grown)
    inplace = field.clone()
    out, grown = extrapolate(inplace, valid, layers, in_place=True)
    assert out.data_ptr() == inplace.data_ptr() and torch.equal(inplace, ref) and torch.equal(grown, ref_grown)
    strided = field.transpose(0, -1).clone().transpose(0, -1)     # not contiguous: written back through a copy
    out, _ = extrapolate(strided, valid, layers, in_place=True)
    assert out.data_ptr() == strided.data_ptr() and torch.equal(strided, ref)
    with native.disabled():
        eager = field.clone()
        extrapolate(eager, valid, layers, in_place=True)
    assert torch.equal(eager, ref)


def test_extrapolation_of_a_known_layer():
    # one valid sample in 2D: its four neighbours take its value, the diagonal ones the next layer
    field = torch.zeros(5, 5, dtype=torch.float64)
    field[2, 2] = 3.0
    valid = torch.zeros(5, 5, dtype=torch.bool)
    valid[2, 2] = True
    out, grown = extrapolate(field, valid, 1)
    assert int(grown.sum()) == 5 and float(out[1, 2]) == float(out[2, 3]) == 3.0 and float(out[1, 1]) == 0.0
    out, grown = extrapolate(field, valid, 2)
    assert int(grown.sum()) == 13 and float(out[1, 1]) == 3.0


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_p2g_means_are_the_splat_sums_divided_as_before_bit_for_bit(dtype):
    # the kernel divides the splat's sums by their weights itself; torch.where over the same sums (p2g's
    # code before session 28) gives the same bits, signed zeros included, and the faces are contiguous
    scene = load_scene("dam3d").with_resolution(20)
    grid = scene.model().grid
    x = seed_particles(scene).x.to(dtype)
    v = torch.randn(x.shape, generator=torch.Generator().manual_seed(2), dtype=dtype)
    u, w = p2g(grid, x, v)
    for a, ref in enumerate(p2g_where(grid, x, v)):
        den = native.splat(x, None, grid.dx, face_offset(3, a), grid.face_shape(a))[0]
        assert torch.equal(u[a], ref) and torch.equal(u[a].signbit(), ref.signbit()) and torch.equal(w[a], den)
        assert u[a].is_contiguous() and bool((den == 0).any()) and bool((den > 0).any())


@pytest.mark.parametrize("name", ["dam2d", "dam3d"])
def test_the_step_transfers_match_the_eager_path(name):
    scene = load_scene(name).with_resolution(24)
    grid = scene.model().grid
    x = seed_particles(scene).x
    v = torch.randn(x.shape, generator=torch.Generator().manual_seed(7))
    fast_u, fast_w = p2g(grid, x, v)
    fast_phi, fast_weights = particle_levelset(grid, x, kernel="linear", return_weights=True)
    fast_shape = particle_levelset(grid, x)                  # the quadratic kernel: editing and measuring
    stacks = [torch.stack([u, 2 * u]) for u in fast_u]
    fast_at = g2p(grid, stacks, x)
    fast_one = g2p(grid, fast_u, x)
    with native.disabled():
        ref_u, ref_w = p2g(grid, x, v)
        ref_phi, ref_weights = particle_levelset(grid, x, kernel="linear", return_weights=True)
        ref_shape = particle_levelset(grid, x)
        ref_at = g2p(grid, stacks, x)
        ref_one = g2p(grid, fast_u, x)
    assert fast_one.shape == ref_one.shape == x.shape and close(fast_one, ref_one, torch.float32)
    for a in range(grid.dim):
        assert close(fast_u[a], ref_u[a], torch.float32) and close(fast_w[a], ref_w[a], torch.float32)
    assert close(fast_weights, ref_weights, torch.float32)
    for fast, ref in ((fast_phi, ref_phi), (fast_shape, ref_shape)):
        # the same cells reached, and there the same distance to 1e-4 cells (the FAR value of the cells no
        # particle reaches would make a tolerance relative to the largest value meaningless)
        reached = ref < 0.5 * FAR * grid.dx
        assert torch.equal(fast < 0.5 * FAR * grid.dx, reached) and bool(reached.any())
        assert float((fast - ref)[reached].abs().max()) <= 1e-4 * grid.dx
    assert fast_at.shape == ref_at.shape and close(fast_at, ref_at, torch.float32)


def test_tensors_that_need_gradients_take_the_differentiable_path():
    grid = Grid((4, 3, 5), 0.1)
    u = [torch.randn(grid.face_shape(a), dtype=torch.float64, requires_grad=True) for a in range(3)]
    x = points(10, (4, 3, 5), torch.float64, 0.1)
    assert not native.usable(x, *u)
    g2p(grid, u, x).sum().backward()
    assert all(ua.grad is not None and float(ua.grad.abs().sum()) > 0 for ua in u)
    with torch.no_grad():
        assert native.usable(x, *u)


def run_python(code, env):
    return subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)


def test_switched_off_the_eager_path_runs_a_step():
    env = dict(os.environ, LIQUIDCTL_NATIVE="0")
    r = run_python("from sim import native; from sim.scene import load_scene, seed_particles; "
                   "from sim.flip import step; sc = load_scene('dam2d').with_resolution(24); "
                   "s, _ = step(seed_particles(sc), sc.model(), 0.01); "
                   "print(native.module() is None, bool(s.x.isfinite().all()))", env)
    assert r.returncode == 0 and r.stdout.split() == ["True", "True"] and r.stderr == ""


def test_a_machine_that_cannot_build_them_says_so_in_one_line_and_goes_on(tmp_path):
    # no ninja on the PATH: torch's loader refuses before compiling anything
    env = dict(os.environ, PATH=str(tmp_path), TORCH_EXTENSIONS_DIR=str(tmp_path / "ext"))
    r = run_python("from sim import native; import torch; from sim.transfer import interpolate; "
                   "print(native.module() is None, float(interpolate(torch.ones(2, 2), torch.zeros(1, 2), 0.1, (0, 0))[0]))",
                   env)
    assert r.returncode == 0 and r.stdout.split() == ["True", "1.0"]
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("liquidctl: compiled transfers unavailable"), r.stderr


def poisson_operator(shape, dtype, seed=0):
    """A ghost-fluid operator on a random liquid (about 70 % of the cells) with random θ faces."""
    from sim.pressure import build_operator, face_weights
    g = torch.Generator().manual_seed(seed)
    grid = Grid(shape, 0.1)
    phi = (torch.rand(shape, generator=g, dtype=dtype) - 0.7) * 0.1
    solid = torch.rand(shape, generator=g) < 0.05
    fluid, w = face_weights(grid, phi, solid)
    return build_operator(fluid, w), fluid


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("shape", [(9, 7), (6, 5, 4), (2, 5, 4), (13, 8, 11)])
def test_the_poisson_operator_and_its_smoother_are_the_eager_ones_bit_for_bit(dtype, shape):
    from sim.pressure import Multigrid
    op, fluid = poisson_operator(shape, dtype)
    g = torch.Generator().manual_seed(3)
    p = torch.randn(shape, generator=g, dtype=dtype) * fluid
    b = torch.randn(shape, generator=g, dtype=dtype) * fluid
    fast = op.apply(p)
    mg = Multigrid(op)
    z = mg.vcycle(b)
    with native.disabled():
        ref = op.apply(p)
        z_ref = mg.vcycle(b)
    assert torch.equal(fast, ref)
    assert torch.equal(z, z_ref)


def test_the_pressure_solve_matches_the_eager_one():
    from sim.pressure import pcg
    op, fluid = poisson_operator((24, 12, 12), torch.float32, seed=5)
    b = torch.randn((24, 12, 12), generator=torch.Generator().manual_seed(6)) * fluid
    x, iters, res = pcg(op, b, 1e-5, 200)
    with native.disabled():
        x_ref, iters_ref, res_ref = pcg(op, b, 1e-5, 200)
    assert iters == iters_ref and res <= 1e-5
    assert close(x, x_ref, torch.float32)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("shape", [(7,), (9, 7), (1, 5, 3), (6, 5, 4), (13, 8, 11)])
def test_the_multigrid_transfers_are_the_eager_ones_bit_for_bit(dtype, shape):
    from sim.pressure import correct, restrict
    g = torch.Generator().manual_seed(8)
    r = torch.randn(shape, generator=g, dtype=dtype)
    r[0] = -0.0                                      # a block of -0 children sums to -0 inside, +0 at a padded end
    coarse = restrict(r)
    xc = torch.randn(coarse.shape, generator=g, dtype=dtype)
    fine = correct(r, xc, 1.8)
    with native.disabled():
        coarse_ref = restrict(r)
        fine_ref = correct(r, xc, 1.8)
    assert torch.equal(coarse, coarse_ref) and torch.equal(torch.signbit(coarse), torch.signbit(coarse_ref))
    assert torch.equal(fine, fine_ref)


def _face_velocity(shape, dtype, seed):
    grid = Grid(shape, 0.1)
    g = torch.Generator().manual_seed(seed)
    return grid, [torch.randn(grid.face_shape(a), generator=g, dtype=dtype) * 0.05 for a in range(len(shape))]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("shape", [(9, 7), (6, 5, 4)])
def test_rk4_is_the_eager_loop_on_the_same_transfers_bit_for_bit(dtype, shape, monkeypatch):
    from liquidctl.deform import integrate
    grid, u = _face_velocity(shape, dtype, 5)
    x = points(3000, shape, dtype, grid.dx, seed=6)
    calls = []
    kernel = native.integrate_faces
    monkeypatch.setattr(native, "integrate_faces", lambda *a: calls.append(1) or kernel(*a))
    y = integrate(u, x, 7, grid, 0.6)
    assert calls == [1]                      # the compiled RK4 is what is compared below
    dt, ref = 0.6 / 7, x
    for _ in range(7):                       # liquidctl.deform.integrate's loop, each stage on the compiled g2p
        k1 = g2p(grid, u, ref)
        k2 = g2p(grid, u, ref + 0.5 * dt * k1)
        k3 = g2p(grid, u, ref + 0.5 * dt * k2)
        k4 = g2p(grid, u, ref + dt * k3)
        ref = ref + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    assert torch.equal(y, ref)
    assert float((y - x).abs().max()) > 0.1 * grid.dx            # the points really move
    with native.disabled():
        assert close(y, integrate(u, x, 7, grid, 0.6), dtype)   # and grid_sample's transfers agree to rounding


def _rectilinear(sizes, dtype, seed):
    """Increasing node coordinates per axis with uneven, not half-cell, spacings (the lookup table's general case)."""
    g = torch.Generator().manual_seed(seed)
    return [torch.cat([torch.zeros(1, dtype=dtype), (0.2 + torch.rand(k - 1, generator=g, dtype=dtype) * 3).cumsum(0)])
            for k in sizes]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("sizes", [(5, 9), (4, 7, 6), (2, 3, 2)])
def test_the_map_lookups_are_the_eager_formulas_bit_for_bit(dtype, sizes):
    """lattice_index and map_take against liquidctl.deform's torch code for the same lattice: points
    beyond the nodes, on them, cells with an infinite bound and cells not ok."""
    from liquidctl.deform import _cell_of, _fractional_index
    from sim.grid import flat_index
    d, h = len(sizes), 0.25
    cs = _rectilinear(sizes, dtype, 7)
    g = torch.Generator().manual_seed(8)
    top = torch.stack([c[-1] for c in cs])
    x = (-0.5 + torch.rand((4000, d), generator=g, dtype=dtype) * (top + 1)) * h
    x[:d * 50] = torch.stack([cs[a][torch.randint(0, sizes[a], (d * 50,), generator=g)] for a in range(d)], 1) * h
    rows = torch.randperm(4000, generator=g)[:2500].sort().values
    si = torch.stack([_fractional_index(x[rows, a] / h, cs[a]) for a in range(d)], 1)
    cells = [k - 1 for k in sizes]
    cell = _cell_of(si, cells)
    flat = flat_index(cell, cells)
    si_n, flat_n = native.lattice_index(x, rows, cs, h)
    assert torch.equal(si_n, si) and torch.equal(flat_n, flat)
    si_all, flat_all = native.lattice_index(x, None, cs, h)
    assert torch.equal(si_all[rows], si) and torch.equal(flat_all[rows], flat)

    worst = [torch.rand(cells, generator=g, dtype=dtype).reshape(-1) * 0.0015 for _ in range(d)]
    worst[0][1::7] = float("inf")
    ok = torch.arange(worst[0].numel()) % 3 != 1
    disp = torch.randn([d, *sizes], generator=g, dtype=dtype)
    tol = 2e-3
    for mask in (None, ok):
        t = si - cell
        bound = torch.zeros(rows.shape, dtype=dtype)
        for a in range(d):
            bound = bound + 4 * t[:, a] * (1 - t[:, a]) * worst[a][flat]
        take = bound <= tol
        if mask is not None:
            take &= mask[flat]
        ref = x.clone()
        ref[rows[take]] = x[rows[take]] + interpolate(disp, si[take], 1.0, [0.0] * d).T * h
        y = x.clone()
        left = native.map_take(x, y, rows, si, flat, h, worst, mask, disp, tol)
        assert 0 < int(take.sum()) < rows.shape[0]
        assert torch.equal(left, rows[~take])
        assert torch.equal(y, ref)


def test_an_empty_row_set_is_no_points_not_all_of_them():
    from liquidctl.deform import _lattice
    x = torch.rand((50, 3), dtype=torch.float64)
    cs = [_lattice(4, 1, torch.float64, "cpu")] * 3
    si, flat = native.lattice_index(x, torch.zeros(0, dtype=torch.long), cs, 0.25)
    assert si.shape == (0, 3) and flat.shape == (0,)
    assert native.lattice_index(x, None, cs, 0.25)[0].shape == (50, 3)
