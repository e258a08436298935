import torch

from sim.grid import Grid
from sim.transfer import g2p, gather, interpolate, p2g, quadratic_stencil, sample_cells, splat, stencil


def test_stencil_weights_sum_to_one_and_splat_conserves_mass():
    torch.manual_seed(0)
    x = torch.rand(1000, 3, dtype=torch.float64)
    st = stencil(x, 0.1, (10, 10, 10), [0.5, 0.5, 0.5])
    assert torch.allclose(st.w.sum(0), torch.ones(1000, dtype=torch.float64))
    assert abs(float(splat(st, None).sum()) - 1000) < 1e-9
    q = quadratic_stencil(x[(x > 0.15).all(1) & (x < 0.85).all(1)], 0.1, (10, 10, 10), [0.5, 0.5, 0.5])
    assert torch.allclose(q.w.sum(0), torch.ones(q.w.shape[1], dtype=torch.float64))   # partition of unity inside


def test_g2p_reproduces_linear_fields_exactly():
    g = Grid((6, 5, 4), 0.2)
    u = [g.face_centers(a, dtype=torch.float64) @ torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64) + a
         for a in range(3)]
    torch.manual_seed(1)
    size = torch.tensor(g.size, dtype=torch.float64)
    x = g.dx / 2 + torch.rand(200, 3, dtype=torch.float64) * (size - g.dx)   # inside every sample lattice
    v = g2p(g, u, x)
    expect = (x @ torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64))[:, None] + torch.arange(3.0, dtype=torch.float64)
    assert torch.allclose(v, expect, atol=1e-12)
    f = g.cell_centers(dtype=torch.float64)[..., 0] * 3
    assert torch.allclose(sample_cells(g, f, x), 3 * x[:, 0], atol=1e-12)


def test_p2g_of_uniform_velocity_is_uniform_where_particles_are():
    torch.manual_seed(2)
    g = Grid((8, 8), 0.125)
    x = torch.rand(5000, 2)
    v = torch.tensor([[0.3, -1.2]]).repeat(5000, 1)
    u, w = p2g(g, x, v)
    for a, val in enumerate((0.3, -1.2)):
        assert torch.allclose(u[a][w[a] > 0], torch.tensor(val), atol=1e-6)


def test_interpolate_equals_the_stencil_gather_inside_and_clamped_outside():
    """The fused grid_sample path (one multiply-add from metres to its coordinates) against the
    explicit multilinear stencil, for single fields and stacks, points outside the lattice included."""
    torch.manual_seed(3)
    for shape, offset in (((7, 5, 4), [0.0, 0.5, 0.5]), ((9, 6), [0.5, 0.0])):
        d = len(shape)
        f = torch.randn((2,) + shape, dtype=torch.float64)
        x = (torch.rand(300, d, dtype=torch.float64) * 1.4 - 0.2) * torch.tensor(shape, dtype=torch.float64) * 0.1
        st = stencil(x, 0.1, shape, offset)
        assert torch.allclose(interpolate(f, x, 0.1, offset), gather(f, st), atol=1e-12)
        assert torch.allclose(interpolate(f[0], x, 0.1, offset), gather(f[0], st), atol=1e-12)
    flat = torch.randn(4, 1, dtype=torch.float64)                 # an axis of one sample: read wherever x is
    x = torch.rand(50, 2, dtype=torch.float64) * 0.4
    assert torch.allclose(interpolate(flat, x, 0.1, [0.5, 0.5]), interpolate(flat.repeat(1, 2), x, 0.1, [0.5, 0.5]))
