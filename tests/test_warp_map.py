"""The node-map post-warp (liquidctl.deform.map_warp) against RK4 of every particle."""
import pytest
import torch

import liquidctl.deform as deform
from liquidctl.basis import BasisField
from liquidctl.deform import MAP_TOL, integrate, map_warp, warp_velocity
from sim import native
from sim.grid import Grid, flat_index
from sim.solids import Solids

N = 16
SHAPE = (32, N, 32)          # wide enough that the wall cells (always integrated) are not most of the slab


def _frame(grid, ppc_side=2, height=0.6):
    """A liquid slab over the lower ``height`` of the box, ppc_side^d particles per cell (m)."""
    h = grid.dx
    ax = [torch.arange(n * ppc_side, dtype=torch.float64) for n in grid.shape]
    ax[1] = ax[1][: int(grid.shape[1] * ppc_side * height)]
    pts = torch.stack(torch.meshgrid(*ax, indexing="ij"), -1).reshape(-1, grid.dim)
    return ((pts + 0.5) / ppc_side * h)


def _count_integrated(monkeypatch):
    seen = []                                  # points per call: the map's nodes, then the particles left to RK4

    def counting(u, x, *args, **kw):
        seen.append(x.shape[0])
        return integrate(u, x, *args, **kw)

    monkeypatch.setattr(deform, "integrate", counting)
    return seen


def test_uniform_flow_is_all_map_and_exact(monkeypatch):
    """A uniform V has an affine flow map: the map interpolates it exactly, wall cells included."""
    g = Grid(SHAPE, 1.0 / N)
    x = _frame(g)
    c = 0.3 * g.dx                                            # 0.3 cells per unit time along y
    u = [torch.zeros(g.face_shape(a), dtype=torch.float64) for a in range(3)]
    u[1].fill_(c)
    seen = _count_integrated(monkeypatch)
    y = map_warp(u, x, 10, g)
    layers = int(x[:, 1].max() / g.dx) + 1                   # occupied cell layers
    # the lattice: the grid's nodes plus the half-cell planes by the walls (n + 3 per axis), along y
    # those of the occupied layers (the floor's half plane among them) and one ring above; an
    # affine map passes the bound at the coarsest stride: its nodes serve every particle
    lattice = (SHAPE[0] + 3) * (SHAPE[2] + 3) * (layers + 3)
    assert len(seen) == 1 and seen[0] < lattice / 8
    assert float((y - x - torch.tensor([0.0, c, 0.0], dtype=x.dtype)).abs().max()) < 1e-12


def test_node_lattice_has_half_cell_planes_by_the_walls():
    c = deform._lattice(5, 1, torch.float64, "cpu")
    assert c.tolist() == [0.0, 0.5, 1.0, 2.0, 3.0, 4.0, 4.5, 5.0]
    assert deform._lattice(9, 4, torch.float64, "cpu").tolist() == [0.0, 0.5, 1.0, 5.0, 8.0, 8.5, 9.0]
    assert torch.equal(deform._fine_position(deform._lattice(9, 4, torch.float64, "cpu"), 9),
                       torch.tensor([0.0, 1, 2, 6, 9, 10, 11], dtype=torch.float64))
    q = torch.linspace(0, 5, 101, dtype=torch.float64)      # piecewise linear between the nodes
    i = deform._fractional_index(q, c)
    assert torch.equal(deform._fractional_index(c, c), torch.arange(8, dtype=torch.float64))
    assert torch.allclose(deform._fine_position(q, 5), i)    # the stride-1 closed form
    lo = i.floor().long().clamp(max=6)
    assert torch.allclose(c[lo] + (i - lo) * (c[lo + 1] - c[lo]), q)


def test_sheared_flow_at_a_wall_maps_the_wall_cells(monkeypatch):
    """A swirl reaching the floor: the floor cells' particles take the map, within the tolerance of RK4."""
    g = Grid(SHAPE, 1.0 / N)
    x = _frame(g)
    field = BasisField(Solids([], g.size), g.dx, 3, 0.1, 2.0)
    theta = torch.tensor([[SHAPE[0] / 2, 1.5, SHAPE[2] / 2, 0.0, 0.0, 0.3, 0.0, 0.0, 0.0, 0.3]], dtype=torch.float64)
    u = warp_velocity(field, theta, g, torch.float64)
    ref = integrate(u, x, 10, g)
    seen = _count_integrated(monkeypatch)
    y = map_warp(u, x, 10, g)
    floor = x[:, 1] < g.dx
    moved = (ref - x).norm(dim=1)[floor] / g.dx
    assert float(moved.max()) > 0.15                          # the floor cells' liquid really moves
    err = (y - ref).norm(dim=1) / g.dx
    assert float(err.max()) < 2 * MAP_TOL
    mapped = (err > 0)[floor]                                 # RK4 of a particle is RK4's, bit for bit
    assert float(mapped.float().mean()) > 0.5
    assert len(seen) == 1 or seen[1] < x.shape[0] / 2


def _swirl(grid, amplitude):
    """A strong curl basis at the slab's surface: shears the liquid by several cells."""
    field = BasisField(Solids([], grid.size), grid.dx, 3, 0.1, 2.0)
    c = [n / 2 for n in grid.shape]
    theta = torch.tensor([[c[0], 0.6 * N, c[2], 0.0, 0.0, amplitude, 0.0, 0.0, 0.0, 0.3]], dtype=torch.float64)
    return warp_velocity(field, theta, grid, torch.float64)


@pytest.mark.parametrize("strides", [(1,), deform.MAP_STRIDES])
def test_sheared_flow_matches_rk4_of_every_particle(monkeypatch, strides):
    """One lattice or the refined ones: each particle within the tolerance of RK4, or RK4's own."""
    g = Grid(SHAPE, 1.0 / N)
    x = _frame(g)
    u = _swirl(g, 5.0)
    ref = integrate(u, x, 10, g)
    seen = _count_integrated(monkeypatch)
    y = map_warp(u, x, 10, g, strides=strides)
    moved = (ref - x).norm(dim=1) / g.dx
    err = (y - ref).norm(dim=1) / g.dx
    assert float((moved > 0.5).float().mean()) > 0.01          # a real deformation, not a near-identity
    assert len(seen) == len(strides) + 1 and 0 < seen[-1] < x.shape[0]   # some cells mapped, some integrated
    assert float(err.max()) < 2 * MAP_TOL
    assert float(err.pow(2).mean().sqrt()) < MAP_TOL / 4
    assert int((err == 0).sum()) >= seen[1]                    # those left to RK4 are RK4's, bit for bit


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_the_compiled_map_is_the_eager_one(dtype, monkeypatch):
    """sim/native.cpp's lookups, map_take and RK4 against the torch code they replace: the same particles
    mapped, to rounding (the stride-1 indices come from a lookup there, a closed form here, so a bound
    at the tolerance may fall either side: such a particle is still within it of RK4)."""
    g = Grid(SHAPE, 1.0 / N)
    x = _frame(g).to(dtype)
    u = [ua.to(dtype) for ua in _swirl(g, 5.0)]
    calls = []
    kernel = native.map_take
    monkeypatch.setattr(native, "map_take", lambda *a: calls.append(1) or kernel(*a))
    y = map_warp(u, x, 10, g)
    assert len(calls) == len(deform.MAP_STRIDES)           # every stride took the compiled path
    with native.disabled():
        y_eager, ref = map_warp(u, x, 10, g), integrate(u, x, 10, g)
    for z in (y, y_eager):
        assert float(((z - ref).norm(dim=1) / g.dx).max()) < 2 * MAP_TOL
    gap = (y - y_eager).norm(dim=1) / g.dx
    assert float((gap <= (1e-5 if dtype == torch.float32 else 1e-11)).float().mean()) > 0.98
    assert float(gap.max()) < 2 * MAP_TOL


def test_fraction_scales_the_map(monkeypatch):
    """The attenuated warp of §5.1 maps through V for the fraction of unit time, like RK4 does."""
    g = Grid(SHAPE, 1.0 / N)
    x = _frame(g)
    u = _swirl(g, 20.0)
    err = (map_warp(u, x, 10, g, 0.4) - integrate(u, x, 10, g, 0.4)).norm(dim=1) / g.dx
    assert float(err.max()) < 2 * MAP_TOL


def test_few_particles_take_rk4_bit_for_bit():
    """A preview set (fewer than three particles per map node) is integrated directly."""
    g = Grid(SHAPE, 1.0 / N)
    x = _frame(g)[::50]
    u = _swirl(g, 20.0)
    assert torch.equal(map_warp(u, x, 10, g), integrate(u, x, 10, g))


def test_occupied_cells_bound_the_map_nodes_from_below():
    """map_warp settles small sets by their occupied cells before building the node set: that holds
    only if the nodes around any set of cells are at least as many as the cells."""
    g = torch.Generator().manual_seed(3)
    shape = [9, 7, 8]
    for n in (1, 5, 60, 400, 504):
        cells = torch.stack([torch.randint(0, k, (n,), generator=g) for k in shape], 1)
        distinct = torch.unique(cells, dim=0).shape[0]
        occupied = deform._occupied(flat_index(cells, shape), shape)
        assert int(occupied.sum()) == distinct             # the scatter counts each occupied cell once
        assert int(deform._ring(occupied).sum()) >= distinct


def test_2d_frames_are_integrated_directly():
    g = Grid((N, N), 1.0 / N)
    x = _frame(g)
    field = BasisField(Solids([], g.size), g.dx, 2, 0.1, 2.0)
    theta = torch.tensor([[N / 2, 0.6 * N, 5.0, 0.0, 0.0, 0.3]], dtype=torch.float64)
    u = warp_velocity(field, theta, g, torch.float64)
    assert torch.equal(map_warp(u, x, 10, g), integrate(u, x, 10, g))


def test_a_swirl_narrower_than_the_coarse_stride_is_not_missed():
    """A stream-function bump 1.5 cells wide sits between the 4-cell nodes, which all see it at rest:
    the coarse strides must not serve its particles (a review found them mapped 1.1 cells off)."""
    from sim.grid import curl_to_faces
    n = 17
    g = Grid((n, n), 1.0 / n)
    ax = torch.arange(n + 1, dtype=torch.float64)
    X, Y = torch.meshgrid(ax, ax, indexing="ij")
    r2 = ((X - 3) ** 2 + (Y - 3) ** 2) / 1.5 ** 2                    # a bump of radius 1.5 cells at node (3, 3)
    psi = 0.5 * g.dx * torch.where(r2 < 1, (1 - r2) ** 2, torch.zeros_like(r2))   # nodes, m² per unit time
    u = curl_to_faces(psi, g.dx)
    side = torch.arange(4 * n, dtype=torch.float64)
    x = ((torch.stack(torch.meshgrid(side, side, indexing="ij"), -1).reshape(-1, 2) + 0.5) / 4) * g.dx   # 16 per cell
    ref = integrate(u, x, 10, g)
    assert float(((ref - x).norm(dim=1) / g.dx).max()) > 0.5             # the swirl moves its liquid
    for strides in ((1,), deform.MAP_STRIDES):
        err = (map_warp(u, x, 10, g, strides=strides) - ref).norm(dim=1) / g.dx
        assert float(err.max()) < 2 * MAP_TOL, strides


@pytest.mark.parametrize("shape", [(9, 7), (6, 5, 8)])
@pytest.mark.parametrize("kernel,padding", [(2, 0), (2, 1), (3, 1)])
def test_the_separable_max_pool_is_torch_max_pool_exactly(shape, kernel, padding):
    x = torch.rand(shape, generator=torch.Generator().manual_seed(4))
    x[x > 0.8] = float("inf")                         # the bound's "not integrated" nodes
    pool = torch.nn.functional.max_pool2d if len(shape) == 2 else torch.nn.functional.max_pool3d
    expect = pool(x[None, None], kernel, stride=1, padding=padding)[0, 0]
    got = deform._pool(x, kernel, padding)
    assert got.shape == expect.shape and torch.equal(got, expect)
    # a hand-checked 1-sample case: the max of each 2-window, −inf padding never wins
    assert torch.equal(deform._pool(torch.tensor([[1.0, 3.0, 2.0]]), 2, 1),
                       torch.tensor([[1.0, 3.0, 3.0, 2.0], [1.0, 3.0, 3.0, 2.0]]))
