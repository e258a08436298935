import pytest
import torch

from sim.grid import Grid, divergence
from sim.pressure import Multigrid, build_operator, face_weights, pcg, project


def column(theta):
    """Two identical columns of 3 fluid cells under 1 air cell; surface θ·dx above the top fluid centre."""
    g = Grid((2, 4), 1.0)
    phi = torch.tensor([-2.5, -1.5, -0.5, 0.5]) + (0.5 - theta)
    phi = phi.repeat(2, 1)
    return g, phi


@pytest.mark.parametrize("theta", [0.25, 0.5, 1.0])
@pytest.mark.parametrize("precond", ["mg", "jacobi"])
def test_hydrostatic_column_exact_pressure(theta, precond):
    g, phi = column(theta)
    assert torch.allclose(phi[0, 2] / (phi[0, 2] - phi[0, 3]), torch.tensor(theta))
    c = 0.7                                              # g·dt, m/s
    u = [torch.zeros(g.face_shape(0)), torch.full(g.face_shape(1), -c)]
    u[1][:, 0] = 0                                       # closed floor
    solid = torch.zeros(g.shape, dtype=torch.bool)
    fluid, w = face_weights(g, phi, solid)
    assert fluid[:, :3].all() and not fluid[:, 3].any()
    assert torch.allclose(w[1][0], torch.tensor([0.0, 1.0, 1.0, 1 / theta, 0.0]))
    op = build_operator(fluid, [x.double() for x in w])
    b = torch.where(fluid, -divergence(u, 1.0), torch.zeros(g.shape)).double()
    p, it, res = pcg(op, b, 1e-12, 50, precond)
    expect = torch.tensor([2 + theta, 1 + theta, theta, 0.0], dtype=torch.float64) * c
    assert torch.allclose(p[0], expect, atol=1e-9) and torch.allclose(p[1], expect, atol=1e-9)
    un, _, info = project(g, u, phi, solid, tol=1e-7)
    assert un[1][:, :4].abs().max() < 1e-5               # water at rest: every face velocity vanishes


@pytest.mark.parametrize("shape", [(24, 17), (12, 9, 10)])
def test_projection_leaves_no_divergence_in_fluid(shape, device):
    torch.manual_seed(0)
    g = Grid(shape, 0.1)
    c = g.cell_centers(device)
    phi = c[..., 1] - 0.55 + 0.15 * torch.sin(7 * c[..., 0])
    solid = (c - 0.5).norm(dim=-1) < 0.22
    u = [torch.randn(g.face_shape(a), device=device) for a in range(g.dim)]
    for a in range(g.dim):
        n = g.shape[a]
        u[a].narrow(a, 0, 1).zero_()
        u[a].narrow(a, n, 1).zero_()
        closed = solid.narrow(a, 0, n - 1) | solid.narrow(a, 1, n - 1)
        u[a].narrow(a, 1, n - 1)[closed] = 0
    un, fluid, info = project(g, u, phi, solid, tol=1e-6)
    assert info.iterations < 60 and info.residual <= 1e-6
    div = divergence(un, g.dx) * g.dx
    before = divergence(u, g.dx) * g.dx
    assert div[fluid].abs().max() < 1e-5 * before[fluid].abs().max() * 10


def test_multigrid_preconditioner_is_symmetric_positive():
    torch.manual_seed(2)
    g = Grid((9, 7), 1.0)
    phi = g.cell_centers()[..., 1] - 5.3
    fluid, w = face_weights(g, phi.double(), torch.zeros(g.shape, dtype=torch.bool))
    mg = Multigrid(build_operator(fluid, w), coarse_cells=4)
    f = fluid.double()
    a, b = torch.randn(g.shape, dtype=torch.float64) * f, torch.randn(g.shape, dtype=torch.float64) * f
    assert abs(float((mg.vcycle(a) * b).sum() - (a * mg.vcycle(b)).sum())) < 1e-9
    assert float((mg.vcycle(a) * a).sum()) > 0


def test_coarse_inverse_of_a_partly_empty_level_is_the_pseudo_inverse():
    """The coarsest level is inverted on its non-empty rows only; that is the whole matrix's pinv."""
    from sim.pressure import _dense_inverse
    g = Grid((8, 6, 5), 1.0)
    phi = g.cell_centers()[..., 1] - 2.6                    # liquid in the lower rows, air above
    fluid, w = face_weights(g, phi.double(), torch.zeros(g.shape, dtype=torch.bool))
    op = build_operator(fluid, w)
    n = op.diag.numel()
    full = torch.zeros(n, n, dtype=torch.float64)
    e = torch.eye(n, dtype=torch.float64)
    for k in range(n):                                        # the matrix, column by column
        full[:, k] = op.apply(e[k].view(op.diag.shape)).reshape(-1)
    assert int((full.abs().sum(1) == 0).sum()) > n // 3       # many empty rows
    assert torch.allclose(_dense_inverse(op), torch.linalg.pinv(full, hermitian=True), atol=1e-10)


def test_multigrid_iterations_grow_slowly_with_resolution():
    its = []
    for n in (32, 64, 128):
        g = Grid((n, n), 1.0 / n)
        c = g.cell_centers()
        phi = c[..., 1] - 0.7
        u = [torch.zeros(g.face_shape(0)), torch.full(g.face_shape(1), -0.1)]
        u[1][:, 0] = 0
        u[1][:, -1] = 0
        _, _, info = project(g, u, phi, torch.zeros(g.shape, dtype=torch.bool), tol=1e-5)
        its.append(info.iterations)
    assert its[-1] <= its[0] + 6, its


@pytest.mark.parametrize("eager", [False, True])
def test_restriction_sums_the_children_and_correction_injects_the_coarse_values(eager):
    import contextlib
    from sim import native
    from sim.pressure import correct, restrict
    with native.disabled() if eager else contextlib.nullcontext():
        coarse = restrict(torch.ones(3, 5))
        # blocks of 2×2 children, the last row and column of blocks cut off by the lattice's end
        assert torch.equal(coarse, torch.tensor([[4.0, 4.0, 2.0], [2.0, 2.0, 1.0]]))
        fine = correct(torch.zeros(3, 5), torch.tensor([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]), 2.0)
    assert torch.equal(fine, 2 * torch.tensor([[1.0, 1, 2, 2, 3], [1, 1, 2, 2, 3], [4, 4, 5, 5, 6]]))


def test_fluid_box_is_the_index_range_of_the_fluid_cells_per_axis():
    from sim.pressure import fluid_box
    fluid = torch.zeros(7, 5, 6, dtype=torch.bool)
    fluid[2, 1, 3] = fluid[4, 3, 1] = True
    assert fluid_box(fluid) == [(2, 5), (1, 4), (1, 4)]
    assert fluid_box(torch.zeros(3, 3, dtype=torch.bool)) is None
    assert fluid_box(torch.ones(4, dtype=torch.bool)) == [(0, 4)]


@pytest.mark.parametrize("shape", [(9, 7), (6, 8, 5)])
def test_face_weights_from_the_fluid_box_are_those_of_the_whole_grid(shape):
    """Only the fluid's bounding box is visited; every weight is bit for bit the whole grid's (the weight
    formula over all cells), with fluid touching walls, solids and open air, and none without fluid."""
    from sim.pressure import _inner_weights

    gen = torch.Generator().manual_seed(3)
    g = Grid(shape, 0.1)
    for lo, hi in [(1, -2), (0, None), (2, 3)]:
        phi = torch.rand(shape, generator=gen) * 0.2 + 0.01            # air everywhere ...
        box = tuple(slice(lo, hi) for _ in shape)
        phi[box] -= torch.rand(phi[box].shape, generator=gen) * 0.3     # ... but in a box, partly liquid
        solid = torch.rand(shape, generator=gen) < 0.15
        phi[(lo,) * len(shape)], solid[(lo,) * len(shape)] = -0.05, False    # one liquid cell at least
        fluid, w = face_weights(g, phi, solid)
        for a in range(len(shape)):
            whole = torch.zeros(g.face_shape(a))
            whole.narrow(a, 1, shape[a] - 1).copy_(_inner_weights(phi, fluid, solid, a))
            assert torch.equal(w[a], whole)
    _, w = face_weights(g, torch.ones(shape), torch.zeros(shape, dtype=torch.bool))
    assert all(not wa.any() for wa in w)
