import pytest
import torch

from sim import native
from sim.grid import Grid, curl_to_faces, divergence, flat_index, gradient, shifted


def test_shifted_fills_outside():
    t = torch.arange(4.0)
    assert shifted(t, 0, 1).tolist() == [1, 2, 3, 0]
    assert shifted(t, 0, -1, fill=9).tolist() == [9, 0, 1, 2]


def test_divergence_of_linear_field_is_exact():
    g = Grid((4, 3), 0.5)
    fx, fy = g.face_centers(0), g.face_centers(1)
    u = [2.0 * fx[..., 0], -3.0 * fy[..., 1]]          # div = 2 - 3 = -1 everywhere
    assert torch.allclose(divergence(u, g.dx), torch.full(g.shape, -1.0))


def test_div_grad_is_the_five_point_laplacian():
    g = Grid((5, 5), 1.0)
    p = torch.zeros(g.shape)
    p[2, 2] = 1.0
    lap = divergence(gradient(p, g.dx), g.dx)
    assert lap[2, 2] == -4 and lap[1, 2] == 1 and lap[2, 3] == 1 and lap[0, 0] == 0
    assert abs(float(lap.sum())) < 1e-6                  # closed boundary: no net flux


def test_curl_is_discretely_divergence_free_2d_and_3d():
    torch.manual_seed(0)
    psi = torch.randn(7, 6, dtype=torch.float64)
    assert divergence(curl_to_faces(psi, 0.1), 0.1).abs().max() < 1e-12
    n = (4, 5, 6)
    h = [torch.randn(n[0], n[1] + 1, n[2] + 1, dtype=torch.float64),
         torch.randn(n[0] + 1, n[1], n[2] + 1, dtype=torch.float64),
         torch.randn(n[0] + 1, n[1] + 1, n[2], dtype=torch.float64)]
    u = curl_to_faces(h, 0.2)
    assert [tuple(x.shape) for x in u] == [(5, 5, 6), (4, 6, 6), (4, 5, 7)]
    assert divergence(u, 0.2).abs().max() < 1e-12


def test_curl_of_linear_stream_function_is_uniform_flow():
    g = Grid((3, 3), 0.25)
    nodes = torch.stack(torch.meshgrid(torch.arange(4.0), torch.arange(4.0), indexing="ij"), -1) * g.dx
    u, v = curl_to_faces(2.0 * nodes[..., 1] - 5.0 * nodes[..., 0], g.dx)   # ψ = 2y − 5x → (2, 5)
    assert torch.allclose(u, torch.full_like(u, 2.0)) and torch.allclose(v, torch.full_like(v, 5.0))


def test_cell_of_is_the_row_major_index_of_the_holding_cell_clamped_to_the_grid():
    g = Grid((4, 3, 2), 0.5)
    x = torch.tensor([[0.0, 0.0, 0.0], [0.49, 0.5, 0.51], [1.99, 1.49, 0.99], [2.0, 1.5, 1.0], [-0.1, 0.2, 0.7]])
    cells = torch.tensor([[0, 0, 0], [0, 1, 1], [3, 2, 1], [3, 2, 1], [0, 0, 1]])
    want = (cells[:, 0] * 3 + cells[:, 1]) * 2 + cells[:, 2]
    assert torch.equal(g.cell_of(x), want) and torch.equal(flat_index(cells, g.shape), want)


def test_cell_values_reads_the_holding_cell_clamped_to_the_grid():
    g = Grid((4, 3, 2), 0.5)
    field = torch.arange(24, dtype=torch.float32).reshape(4, 3, 2)
    x = torch.tensor([[0.0, 0.0, 0.0], [0.49, 0.5, 0.51], [1.99, 1.49, 0.99], [2.0, 1.5, 1.0], [-0.1, 0.2, 0.7]])
    want = torch.tensor([0.0, 3.0, 23.0, 23.0, 1.0])        # the cells of the test above, (i·3 + j)·2 + k
    assert torch.equal(g.cell_values(field, x), want)
    assert torch.equal(g.cell_values(field.reshape(-1), x), want)    # a flat field reads the same
    with native.disabled():
        assert torch.equal(g.cell_values(field, x), want)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_compiled_cell_values_are_the_eager_gathers_bit_for_bit(dtype):
    gen = torch.Generator().manual_seed(7)
    for shape, dx in (((37, 21, 13), 0.03), ((40, 25), 0.07)):
        g = Grid(shape, dx)
        size = torch.tensor(shape, dtype=dtype) * dx
        x = (torch.rand(50_000, len(shape), generator=gen, dtype=dtype) * 1.1 - 0.05) * size
        # points on cell faces (x / dx an exact or nearly exact integer) and off the grid
        x[:5000] = torch.randint(-1, max(shape) + 2, (5000, len(shape)), generator=gen).to(dtype) * dx
        # (not +inf: its eager conversion to an integer is the machine's, 0 on x86, the last cell on ARM)
        x[0, 0], x[2, 0] = float("nan"), -float("inf")
        for field in (torch.randn(shape, generator=gen, dtype=dtype), torch.rand(shape, generator=gen) > 0.5):
            got = g.cell_values(field, x)
            with native.disabled():
                want = g.cell_values(field, x)
            assert got.dtype == field.dtype and torch.equal(got, want)
