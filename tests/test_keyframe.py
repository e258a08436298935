"""Keyframe designer (§4): bases, ramp, objective, LM solve, post-warp."""
import math

import pytest
import torch

from liquidctl.basis import BasisField, n_params, ramp
from liquidctl.controls import drag, neighbour_laplacian, resample_polyline, stroke
from liquidctl.keyframe import EditParams, edit_keyframe, mean_spacing, warp
from liquidctl.objective import interp_with_gradient, make_residual
from liquidctl.preprocess import downsample, preprocess
from sim.scene import parse_scene, seed_particles
from sim.solids import Shape, Solids

torch.manual_seed(0)


def random_theta(dim, n=4, lo=3.0, hi=13.0):
    k = n_params(dim)
    th = torch.randn(n, k, dtype=torch.float64) * 0.5
    th[:, :dim] = lo + torch.rand(n, dim, dtype=torch.float64) * (hi - lo)
    return th


def field(dim, obstacles=()):
    return BasisField(Solids(list(obstacles), [0.5] * dim), 1 / 32, dim, f0=0.3, epsilon=2.0)


def test_ramp_of_eq4():
    p = torch.tensor([-2.0, -1.0, 0.0, 0.5, 1.0, 3.0], dtype=torch.float64)
    assert torch.allclose(ramp(p), torch.tensor([-1, -1, 0, (15 / 16 - 10 / 64 + 3 / 256), 1, 1], dtype=torch.float64))
    q = torch.tensor([0.999999], dtype=torch.float64)
    assert abs(float((ramp(q + 1e-7) - ramp(q)) / 1e-7)) < 1e-6       # C1 at the ends


@pytest.mark.parametrize("dim", [2, 3])
def test_velocity_gradcheck_and_analytic_jet(dim):
    f = field(dim, [Shape("sphere", {"center": [0.25] * dim, "radius": 0.06})])
    th = random_theta(dim, 3).requires_grad_(True)
    x = (4 + torch.rand(5, dim, dtype=torch.float64) * 8).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a, b: f.velocity(a, b), (x, th))
    V, Jx, Jp = f.jet(x.detach(), th.detach())
    ax, at = torch.autograd.functional.jacobian(lambda a, b: f.velocity(a, b), (x.detach(), th.detach()))
    assert torch.allclose(V, f.velocity(x.detach(), th.detach()))
    assert torch.allclose(Jx, torch.einsum("pdqe->pde", ax * torch.eye(5, dtype=torch.float64)[:, None, :, None]), atol=1e-6)
    assert torch.allclose(Jp.reshape(5, dim, -1), at.reshape(5, dim, -1), atol=1e-8)


def wide_field(dim):
    """64 cells a side with a ball in the middle: points both near the ramp and away from it."""
    ball = Shape("sphere", {"center": [0.5] * dim, "radius": 0.1})
    return BasisField(Solids([ball], [1.0] * dim), 1 / 32, dim, f0=0.3, epsilon=2.0)


@pytest.mark.parametrize("dim", [2, 3])
def test_block_jet_equals_the_reference_jet_and_autograd(dim):
    """The solver's per-block jet (jet_blocks, and jet in the reference layout) against jet_reference:
    1e-12 relative in float64 (∂V/∂x 1e-10: near solids both take ∂M/∂y from a 1e-4-cell central
    difference, ~1e-12 of rounding each, summed in another order; measured 4e-12), 1e-5 in float32;
    away from solids also against autograd of the ramped potentials' curl (an independent derivative);
    the fast velocity against the ramped one."""
    f = wide_field(dim)
    th = random_theta(dim, 5, lo=4, hi=28)
    x = 1 + torch.rand(300, dim, dtype=torch.float64, generator=torch.Generator().manual_seed(1)) * 30
    near = f.near_solid(f._offsets(x)).view(300, -1).any(1)
    assert 20 < int(near.sum()) < 280                          # both paths are exercised
    for dt, tol in ((torch.float64, 1e-12), (torch.float32, 1e-5)):
        fast, ref = f.jet(x.to(dt), th.to(dt)), f.jet_reference(x.to(dt), th.to(dt))
        for a, b, t in zip(fast, ref, (tol, max(tol, 1e-10), tol)):
            assert (a - b).abs().max() <= t * b.abs().max()
        ramped = f._curl(f.ramped_potential(f._offsets(x.to(dt)), th.to(dt)).view(300, 2 * dim, f.c))
        assert (f.velocity(x.to(dt), th.to(dt)) - ramped).abs().max() <= tol * ramped.abs().max()
        # Σ_n H_n as the grid discretisation evaluates it (a matrix product in float64) against potentials()
        nodes = (torch.rand(5000, dim, dtype=torch.float64, generator=torch.Generator().manual_seed(3)) * 32).to(dt)
        H = f.potentials(nodes, th.to(dt)).sum(1)
        assert (f.potential_sum(nodes, th.to(dt), chunk=1000) - H).abs().max() <= 100 * tol * H.abs().max()
    xf = x[~near][:6]

    def reference_velocity(a, b):
        return f._curl(f.ramped_potential(f._offsets(a), b).view(a.shape[0], 2 * dim, f.c))

    ax, at = torch.autograd.functional.jacobian(reference_velocity, (xf, th))
    V, Jx, Jp = f.jet(xf, th)
    assert torch.allclose(Jx, torch.einsum("pdqe->pde", ax * torch.eye(6, dtype=torch.float64)[:, None, :, None]),
                          atol=1e-12)
    assert torch.allclose(Jp.reshape(6, dim, -1), at.reshape(6, dim, -1), atol=1e-12)
    assert torch.autograd.gradcheck(lambda a, b: f.velocity(a, b), (xf[:3].clone().requires_grad_(True),
                                                                     th.clone().requires_grad_(True)))


@pytest.mark.parametrize("dim", [2, 3])
def test_pull_back_tangents_equal_the_reference_path(dim):
    """D⁻¹ and its tangent-linear Jacobian through jet_blocks (points-last layout, d² multiply-adds
    per step) against pull_back_reference (jet_reference, dense (P, d, n) tangents): 1e-12 in float64."""
    from liquidctl.deform import pull_back, pull_back_reference
    f = wide_field(dim)
    th = random_theta(dim, 4, lo=4, hi=28)
    L = 1 + torch.rand(80, dim, dtype=torch.float64, generator=torch.Generator().manual_seed(2)) * 30
    y, Y = pull_back(f, th, L, 6)
    y0, Y0 = pull_back_reference(f, th, L, 6)
    assert (y - y0).abs().max() < 1e-12 * y0.abs().max()
    assert (Y - Y0).abs().max() < 1e-12 * Y0.abs().max()
    assert (pull_back(f, th, L, 6, False)[0] - y0).abs().max() < 1e-12 * y0.abs().max()   # the residual-only path


@pytest.mark.parametrize("dim", [2, 3])
def test_curl_of_h_is_divergence_free(dim):
    f = field(dim, [Shape("sphere", {"center": [0.25] * dim, "radius": 0.06})])
    th = random_theta(dim)
    x = 3 + torch.rand(200, dim, dtype=torch.float64) * 10
    eye = torch.eye(dim, dtype=torch.float64)
    div = sum((f.velocity(x + eye[a], th)[:, a] - f.velocity(x - eye[a], th)[:, a]) / 2 for a in range(dim))
    scale = f.velocity(x, th).abs().max()
    assert div.abs().max() < 1e-12 * max(1.0, float(scale)) * 100


@pytest.mark.parametrize("dim", [2, 3])
def test_grid_velocity_reuses_the_node_ramp_and_equals_the_ramped_potential(dim, monkeypatch):
    """V on the grid takes the solids' ramp at the nodes from node_ramp's cache after the first call: the
    same faces bit for bit as H_R of every node (BasisField.ramped_potential, chunk by chunk), no
    solid distance at the nodes on a second call (nor for other solids objects describing the same
    solids: another sequence of the scene), and over the cap's size nothing kept."""
    from liquidctl import deform
    from sim.grid import Grid, curl_to_faces

    n = 12
    g = Grid((n,) * dim, 0.5 / n)
    ball = Shape("sphere", {"center": [0.25] * dim, "radius": 0.1})
    f = BasisField(Solids([ball], g.size), g.dx, dim)
    th = random_theta(dim, lo=1.0, hi=n - 1.0)
    nodes = torch.stack(torch.meshgrid(*[torch.arange(n + 1.0, dtype=torch.float64)] * dim, indexing="ij"), -1)
    chunk = 500                                                 # several chunks of nodes
    flat = nodes.reshape(-1, dim)
    H = torch.cat([f.ramped_potential(flat[i:i + chunk], th) for i in range(0, flat.shape[0], chunk)])
    H = H.view(*nodes.shape[:-1], f.c)
    if dim == 2:
        ref = curl_to_faces(H[..., 0], 1.0)
    else:
        ref = curl_to_faces([(H[1:, :, :, 0] + H[:-1, :, :, 0]) / 2, (H[:, 1:, :, 1] + H[:, :-1, :, 1]) / 2,
                             (H[:, :, 1:, 2] + H[:, :, :-1, 2]) / 2], 1.0)
    monkeypatch.setattr(deform, "_NODE_RAMPS", type(deform._NODE_RAMPS)())
    first = deform.grid_velocity(f, th, g, chunk=chunk)
    assert all(torch.equal(a, b) for a, b in zip(first, ref)) and len(deform._NODE_RAMPS) == 1
    calls = []
    with monkeypatch.context() as m:
        m.setattr(BasisField, "ramp_matrix", lambda self, y: calls.append(y) or 1 / 0)
        again = deform.grid_velocity(f, th, g, chunk=chunk)
        same = BasisField(Solids([Shape("sphere", {"center": [0.25] * dim, "radius": 0.1})], g.size), g.dx, dim)
        other = deform.grid_velocity(same, th, g, chunk=chunk)
    assert not calls and all(torch.equal(a, b) and torch.equal(a, c) for a, b, c in zip(again, ref, other))
    moved = BasisField(Solids([Shape("sphere", {"center": [0.26] * dim, "radius": 0.1})], g.size), g.dx, dim)
    deform.grid_velocity(moved, th, g, chunk=chunk)
    assert len(deform._NODE_RAMPS) == 2                         # other solids: their own entry
    monkeypatch.setattr(deform, "NODE_RAMP_MAX", 0)             # over the cap: computed, not kept
    monkeypatch.setattr(deform, "_NODE_RAMPS", type(deform._NODE_RAMPS)())
    assert all(torch.equal(a, b) for a, b in zip(deform.grid_velocity(f, th, g, chunk=chunk), ref))
    assert len(deform._NODE_RAMPS) == 0


@pytest.mark.parametrize("dim", [2, 3])
def test_ramp_makes_velocity_tangent_to_walls_and_solids(dim):
    # its own draws: on the global generator the points depended on which tests ran before it in
    # the worker; the free field crosses the ball at 0.44 of its top speed with these draws, 0.3 asked
    torch.manual_seed(0)
    th = random_theta(dim, lo=1.0, hi=15.0)
    f = BasisField(Solids([], [0.5] * dim), 1 / 32, dim, f0=0.3)
    on = 1 + torch.rand(300, dim, dtype=torch.float64) * 14
    on[:, 0] = 0.0                                                      # the x = 0 wall
    V = f.velocity(on, th)
    assert V[:, 0].abs().max() < 1e-12 * V.abs().max()                  # exact on axis-aligned walls
    # a curved solid: the curl by central differences at one cell leaves an O(h²) normal part
    ball = Shape("sphere", {"center": [0.25] * dim, "radius": 0.2})
    f = BasisField(Solids([ball], [0.5] * dim), 1 / 32, dim, f0=0.3)
    u = torch.randn(300, dim, dtype=torch.float64)
    n = u / u.norm(dim=1, keepdim=True)
    on = (0.25 + 0.2 * n) * 32
    th[:, :dim] = on[:4] + 2 * n[:4]                                    # bases just outside the ball
    V = f.velocity(on, th)
    free = BasisField(Solids([], [0.5] * dim), 1 / 32, dim, f0=0.3).velocity(on, th)
    assert (V * n).sum(1).abs().max() < 0.15 * V.norm(dim=1).max()
    assert (free * n).sum(1).abs().max() > 0.3 * free.norm(dim=1).max()  # without the ramp it would cross


def test_residual_jacobian_matches_autograd():
    dim = 2
    f = field(dim)
    dist = torch.rand(16, 16, dtype=torch.float64) * 3
    L = torch.stack([torch.linspace(5, 11, 7), torch.full((7,), 9.0)], 1).double()
    c = stroke(L, "free_surface")
    d = drag(torch.tensor([6.0, 6.0]).double(), torch.tensor([7.0, 8.0]).double())
    fun = make_residual(f, {"free_surface": dist}, [c, d], n_a=4, w_r=0.1, w_l=0.2, w_a=0.01)
    th = random_theta(dim, 3, lo=5, hi=11)
    r, J = fun(th, True)
    Ja = torch.autograd.functional.jacobian(lambda t: fun(t, False)[0], th).reshape(r.shape[0], -1)
    assert torch.allclose(J, Ja, atol=1e-7)
    assert torch.autograd.gradcheck(lambda t: fun(t, False)[0], (th.clone().requires_grad_(True),))


def test_quadratic_bspline_lookup_is_exact_for_linear_fields():
    g = torch.arange(10, dtype=torch.float64)
    fld = (2 * g[:, None] - 3 * g[None, :]) * 0.5
    y = 2 + torch.rand(50, 2, dtype=torch.float64) * 6
    v, grad = interp_with_gradient(fld, y)
    assert torch.allclose(v, (2 * (y[:, 0] - 0.5) - 3 * (y[:, 1] - 0.5)) * 0.5)
    assert torch.allclose(grad, torch.tensor([[1.0, -1.5]], dtype=torch.float64).expand(50, 2))


def test_controls_sampling_and_laplacian():
    pts = torch.tensor([[0.0, 0.0], [10.0, 0.0]], dtype=torch.float64)
    L = resample_polyline(pts, 1.0)
    assert L.shape[0] == 11 and torch.allclose(L[:, 0], torch.arange(11.0, dtype=torch.float64))
    lap = neighbour_laplacian(L, 2.0).to_dense()
    assert torch.allclose(lap.sum(1), torch.zeros(11, dtype=torch.float64))
    assert math.isclose(float(lap[5, 4]), 0.25) and float(lap[5, 8]) == 0


# ------------------------------------------------------------------ scenes
def tank(dim=2, res=32, obstacles=""):
    size = "[1.0, 1.0]" if dim == 2 else "[1.0, 1.0, 1.0]"
    box = '{ min = [0.0, 0.0], max = [1.0, 0.4] }' if dim == 2 else '{ min = [0.0, 0.0, 0.0], max = [1.0, 0.4, 1.0] }'
    import tomllib
    text = f"dim = {dim}\nsize = {size}\nresolution = {res}\nfps = 30\nframes = 2\n[[liquid]]\nbox = {box}\n{obstacles}"
    sc = parse_scene(tomllib.loads(text), "tank")
    return sc, sc.model(), seed_particles(sc).x


def bump(h, height, x0=0.35, x1=0.65, n=20):
    xs = torch.linspace(x0, x1, n)
    return torch.stack([xs, 0.4 + height * h * torch.sin(torch.pi * (xs - x0) / (x1 - x0))], 1)


def nearest(a, b):
    return torch.cdist(a.double(), b.double()).min(1).values


@pytest.fixture(scope="module")
def tank2d():
    sc, m, x = tank()
    return sc, m, x, preprocess(m, x)


@pytest.fixture(scope="module")
def bump_edit(tank2d):
    sc, m, x, fr = tank2d
    pts = bump(sc.dx, 5.0)
    res = edit_keyframe(m, x, [stroke(pts.double() / sc.dx, "free_surface")], EditParams(), frame=fr)
    return pts, res


def test_preprocess_subsets(tank2d):
    sc, m, x, fr = tank2d
    S, B, M = fr.subsets["free_surface"], fr.subsets["boundary"], fr.subsets["medial"]
    assert bool((x[S][:, 1] > 0.4 - 2 * sc.dx).all()) and S.sum() > 30
    assert bool((m.solids.sdf(x[B]) < 1.5 * sc.dx).all()) and B.sum() > 30
    mid = M & (x[:, 0] > 0.3) & (x[:, 0] < 0.7)
    assert mid.sum() > 5 and abs(float(x[mid][:, 1].mean()) - 0.2) < 1.5 * sc.dx   # the tank's mid-plane


def test_opening_drops_a_splash():
    sc, m, x = tank(obstacles="")
    drop = 0.5 + (torch.rand(40, 2) - 0.5) * 0.04 + torch.tensor([0.0, 0.3])   # a 1-cell droplet at y≈0.8
    fr = preprocess(m, torch.cat([x, drop]))
    assert bool(fr.main[: x.shape[0]].float().mean() > 0.99) and not bool(fr.main[x.shape[0]:].any())


def test_stroke_bump_reaches_the_stroke(tank2d, bump_edit):
    sc, m, x, fr = tank2d
    pts, res = bump_edit
    before = float(nearest(pts, x).mean()) / sc.dx
    after = float(nearest(pts, res.x).mean()) / sc.dx
    assert before >= 3.0 and after <= 1.0, (before, after)
    assert res.report["iterations"] <= 100
    assert res.x.shape == x.shape                                        # same particles, same order


def test_edit_preserves_volume(tank2d, bump_edit):
    sc, m, x, fr = tank2d
    pts, res = bump_edit
    assert abs(res.report["volume_change"]) < 0.01
    # NN spacing of a disordered (uniformly random) particle set under the same warp;
    # the seeded set is stratified and any shear makes it less regular, which shrinks NN distances
    u = torch.rand(20000, 2) * torch.tensor([1.0, 0.4])
    u2 = warp(m, EditParams(), res.theta, u)
    assert abs(mean_spacing(u2) / mean_spacing(u) - 1) < 0.01


def test_locality_and_f0(tank2d, bump_edit):
    sc, m, x, fr = tank2d
    pts, res = bump_edit
    dist = nearest(x, pts) / sc.dx
    disp = (res.x - x).norm(dim=1)
    # the bump's volume has to come from the liquid around it, so motion decays smoothly
    # with distance (~5 % of the peak at 12 cells for this 5-cell bump); beyond 14 cells it is still
    assert float(disp[dist > 14].max()) < 0.05 * float(disp.max())
    tight = edit_keyframe(m, x, [stroke(pts.double() / sc.dx, "free_surface")], EditParams(f0=1.0), frame=fr)
    d_tight = (tight.x - x).norm(dim=1)

    def reach(d):                      # distance (cells) within which 95 % of the displacement lies
        order = dist.argsort()
        c = d[order].cumsum(0)
        return float(dist[order][int((c < 0.95 * c[-1]).sum())])
    assert reach(d_tight) < reach(disp)


def test_drag_moves_liquid_to_target(tank2d):
    sc, m, x, fr = tank2d
    s, t = torch.tensor([0.3, 0.38]), torch.tensor([0.36, 0.46])
    res = edit_keyframe(m, x, [drag(s.double() / sc.dx, t.double() / sc.dx)], EditParams(), frame=fr)
    moved = warp(m, EditParams(), res.theta, s[None])
    assert float((moved[0] - t).norm()) < 0.5 * sc.dx
    near = (x - s).norm(dim=1) < 0.5 * sc.dx
    assert float((res.x[near] - t).norm(dim=1).mean()) < 1.0 * sc.dx


def test_no_particle_enters_a_solid():
    sc, m, x = tank(obstacles='[[solid]]\nbox = { min = [0.45, 0.3], max = [0.55, 0.6] }\n')
    fr = preprocess(m, x)
    pts = bump(sc.dx, 6.0, 0.2, 0.5)
    res = edit_keyframe(m, x, [stroke(pts.double() / sc.dx, "free_surface")], EditParams(), frame=fr)
    assert bool((m.solids.sdf(res.x) >= 0).all())
    assert float((res.x - x).norm(dim=1).max()) > 2 * sc.dx


def test_regularisation_weights_behave_as_fig8(tank2d):
    sc, m, x, fr = tank2d
    # a jagged stroke: the Laplacian term trades fit for smoothness
    xs = torch.linspace(0.3, 0.7, 25)
    pts = torch.stack([xs, 0.4 + sc.dx * (4 + 2 * torch.sign(torch.sin(xs * 60)))], 1)
    ctl = [stroke(pts.double() / sc.dx, "free_surface")]
    fit = {}
    for w_l in (0.01, 10.0):
        r = edit_keyframe(m, x, ctl, EditParams(w_l=w_l), frame=fr)
        fit[w_l] = float(nearest(pts, r.x).mean())
    assert fit[10.0] > fit[0.01]
    disp = {}
    for w_r in (0.001, 1.0):
        r = edit_keyframe(m, x, ctl, EditParams(w_r=w_r), frame=fr)
        disp[w_r] = float((r.x - x).norm(dim=1).mean())
    assert disp[1.0] < disp[0.001]


def test_3d_bump_on_tank():
    sc, m, x = tank(3, 20)
    fr = preprocess(m, x)
    t = torch.linspace(0.3, 0.7, 12)
    pts = torch.stack([t, 0.4 + 5.5 * sc.dx * torch.sin(torch.pi * (t - 0.3) / 0.4), torch.full_like(t, 0.5)], 1)
    res = edit_keyframe(m, x, [stroke(pts.double() / sc.dx, "free_surface")], EditParams(), frame=fr)
    before, after = float(nearest(pts, x).mean()) / sc.dx, float(nearest(pts, res.x).mean()) / sc.dx
    assert before >= 3.0 and after <= 1.0, (before, after)
    assert abs(res.report["volume_change"]) < 0.01
    assert bool((m.solids.sdf(res.x) >= 0).all())


def test_downsample_keeps_the_shape(tank2d):
    sc, m, x, fr = tank2d
    y = downsample(m, x, fr.phi, factor=2)
    H = 2 * sc.dx
    assert 0.2 * x.shape[0] / 4 < y.shape[0] < 0.35 * x.shape[0]          # about one per coarse cell
    assert float(nearest(y, x).max()) < sc.dx                             # nothing outside the liquid
    assert float(nearest(x, y).max()) < 1.25 * H                          # and the liquid is covered (corners shrink a little)
    assert float(y[:, 1].max()) > 0.4 - H and float(y[:, 1].min()) < H


def test_downsample_of_no_liquid_is_empty(tank2d):
    """An opening can take all the liquid out of phi (a design grid too coarse for it): no candidates."""
    sc, m, x, fr = tank2d
    y = downsample(m, x, torch.ones_like(fr.phi), factor=2)
    assert y.shape == (0, 2) and y.dtype == x.dtype


def test_mean_spacing_exact_on_a_lattice_and_subsampled_estimate():
    # a cubic lattice of spacing 0.1: every nearest neighbour is 0.1 away
    g = torch.stack(torch.meshgrid(*[torch.arange(20, dtype=torch.float64) * 0.1] * 3, indexing="ij"), -1).reshape(-1, 3)
    assert abs(mean_spacing(g) - 0.1) < 1e-12 and abs(mean_spacing(g, max_queries=500) - 0.1) < 1e-12
    u = torch.rand(40_000, 3, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    assert abs(mean_spacing(u, max_queries=4_000) / mean_spacing(u) - 1) < 0.01
