"""bench/sim_bench.py's transfer floor and memory reports (issue 12, targets 1 and 4) on tiny grids."""
import math
import sys
from pathlib import Path

import torch

from sim import native
from sim.grid import Grid
from sim.scene import load_scene, seed_particles
from sim.transfer import face_offset, splat, stencil

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from sim_bench import (floor_gather, floor_scatter, floor_stencil, simulate_peak_rss,  # noqa: E402
                       step_allocations, transfer_floor)


def particles(n, shape, dx, seed=0):
    g = torch.Generator().manual_seed(seed)
    size = torch.tensor(shape, dtype=torch.float32) * dx
    return torch.rand((n, len(shape)), generator=g) * size, torch.randn((n, len(shape)), generator=g)


def test_floor_weights_of_one_particle_are_its_multilinear_weights():
    # 2D, 4×3 cells of 0.5 m; x-face lattice 5×3, samples at (i·dx, (j+½)·dx): the particle at (0.6, 0.45)
    # is at (1.2, 0.4) samples, between columns 1, 2 (0.8, 0.2) and rows 0, 1 (0.6, 0.4)
    idx, w, n = floor_stencil(torch.tensor([[0.6, 0.45]]), 0.5, (4, 3), 0)
    assert n == 15
    assert idx[:, 0].tolist() == [1 * 3 + 0, 1 * 3 + 1, 2 * 3 + 0, 2 * 3 + 1]
    assert torch.allclose(w[:, 0], torch.tensor([0.8 * 0.6, 0.8 * 0.4, 0.2 * 0.6, 0.2 * 0.4]))


def test_floor_scatter_is_the_simulators_splat_of_the_same_particles():
    shape, dx = (6, 4, 5), 0.25
    x, v = particles(500, shape, dx)
    st = [floor_stencil(x, dx, shape, a) for a in range(3)]
    grids = floor_scatter(st, v)
    grid = Grid(shape, dx)
    for a in range(3):
        ref = splat(stencil(x, dx, grid.face_shape(a), face_offset(3, a)), v[:, a]).reshape(-1)
        assert torch.allclose(grids[a], ref, atol=1e-5)
        assert torch.allclose(st[a][1].sum(0), torch.ones(500))


def test_floor_gather_reproduces_a_linear_field_exactly():
    # multilinear interpolation is exact for a linear field; keep particles inside so nothing is clamped
    shape, dx = (5, 4, 3), 0.5
    x, v = particles(300, shape, dx, seed=1)
    x = x.clamp(dx, 1.0)
    st = [floor_stencil(x, dx, shape, a) for a in range(3)]
    grids = []
    for a in range(3):
        fs = list(shape)
        fs[a] += 1
        axes = torch.meshgrid(*[(torch.arange(m) + (0.0 if b == a else 0.5)) * dx for b, m in enumerate(fs)],
                              indexing="ij")
        grids.append((1.0 + 2.0 * axes[0] - axes[1] + 0.5 * axes[2]).reshape(-1))
    out = floor_gather(st, grids)
    expect = (1.0 + 2.0 * x[:, 0] - x[:, 1] + 0.5 * x[:, 2])[:, None].expand(-1, 3)
    assert torch.allclose(out, expect, atol=1e-5)


def test_transfer_floor_times_every_part():
    x, v = particles(2000, (8, 4, 4), 0.125)
    t = transfer_floor(x, v, 0.125, (8, 4, 4), repeats=2)
    assert set(t) == {"floor_s", "weights_s", "scatter_s", "gather_s"}
    assert all(0 < s < 5 for s in t.values())
    assert t["floor_s"] >= max(t["weights_s"], t["scatter_s"], t["gather_s"])


def vm_rss_bytes():
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmRSS:")) * 1024


def test_simulate_peak_rss_reports_a_fresh_process():
    # this process holds 256 MiB more than the child can need: a peak inherited through fork + exec (as
    # ru_maxrss is on Linux) would read at least this process's resident size
    ballast = torch.ones(64 * 2 ** 20)
    r = simulate_peak_rss("dam3d", 8, 2)
    assert r["peak_rss_bytes"] < vm_rss_bytes()
    del ballast
    n = seed_particles(load_scene("dam3d").with_resolution(8)).x.shape[0]
    assert r["particles"] == n and r["cells"] == [8, 4, 4] and r["frames"] == 2 and r["substeps"] >= 1
    # torch alone keeps well over 50 MiB resident; the run's peak includes the imports
    assert r["peak_rss_bytes"] >= r["imports_rss_bytes"] > 50 * 2 ** 20
    assert r["seed_rss_bytes"] > 50 * 2 ** 20
    assert r["particle_tensor_bytes"] == n * 3 * 4
    assert math.isclose(r["above_imports_particle_tensors"],
                        (r["peak_rss_bytes"] - r["imports_rss_bytes"]) / (n * 12))


def test_step_allocations_finds_the_stencils():
    with native.disabled():                              # the eager transfers, whose stencils are known
        r = step_allocations("dam3d", 8, steps=2, top=1000)
    n = r["particles"]
    assert r["particle_tensor_bytes"] == n * 12 and len(r["per_step"]) == 2
    for s in r["per_step"]:
        assert 0 < s["peak_live_bytes"] <= s["allocated_bytes"] and s["allocations"] > 0
    largest = [s["largest_bytes"] for s in r["sites"]]
    assert largest == sorted(largest, reverse=True)
    # the face stencils' weights: 2^3 samples × N float32 from one op in sim/transfer.py's _outer, = 8/3 tensors
    outer = [s for s in r["sites"] if s["site"] == "sim/transfer.py:_outer"]
    assert outer and max(s["largest_bytes"] for s in outer) == 8 * n * 4
    assert math.isclose(max(s["largest_particle_tensors"] for s in outer), 8 / 3)
    if native.module() is not None:                      # the compiled transfers build no stencils at all
        fast = step_allocations("dam3d", 8, steps=2, top=1000)
        assert not [s for s in fast["sites"] if s["site"] == "sim/transfer.py:_outer"]
        # what the transfers still allocate is their result: G2P's 3 channels × N × 3, no 2^3 × N stencil
        transfer = [s for s in fast["sites"] if s["site"].startswith(("sim/transfer.py", "sim/native.py"))]
        assert transfer and max(s["largest_bytes"] for s in transfer) <= 3 * n * 12


def test_p2g_building_its_own_stencils_equals_p2g_on_precomputed_ones():
    # sim.flip.step lets p2g build one face stencil at a time (issue 12: holding all d through the step kept
    # 16 N×3 float32 tensors' worth live); the transfer must be bit for bit the same
    from sim.transfer import face_stencils, p2g
    shape, dx = (6, 4, 5), 0.25
    x, v = particles(700, shape, dx, seed=2)
    grid = Grid(shape, dx)
    with native.disabled():                              # the compiled p2g: tests/test_native.py
        u0, w0 = p2g(grid, x, v, face_stencils(grid, x))
        u1, w1 = p2g(grid, x, v)
    assert all(torch.equal(a, b) for a, b in zip(u0 + w0, u1 + w1))
