"""Mesh patches: loading and clean-up, cotangent Laplacian, shaping the surface (§4 Remarks)."""
import struct
import time
import tomllib

import numpy as np
import pytest
import torch

from liquidctl.keyframe import EditParams, edit_keyframe, solve_controls
from liquidctl.lift import sample_trilinear
from liquidctl.patches import PatchError, cotan_laplacian, load_patch, patch_control
from liquidctl.preprocess import preprocess
from sim.levelset import particle_levelset, redistance
from sim.scene import parse_scene, seed_particles


pytestmark = pytest.mark.usefixtures("one_thread")


H = 0.05


@pytest.fixture(scope="module")
def tank():
    text = """fps = 30
frames = 2
dim = 3
size = [1.0, 0.8, 0.6]
dx = 0.05
[[liquid]]
box = { min = [0.0, 0.0, 0.0], max = [1.0, 0.4, 0.6] }
"""
    sc = parse_scene(tomllib.loads(text), "tank")
    m, x = sc.model(), seed_particles(sc).x
    return m, x, preprocess(m, x)


# ------------------------------------------------------------------ mesh files written at test time
def dome(n):
    """A dome over [-1, 1]² (height cos²(π r / 2), 1 at the centre) as an n×n grid: (V, F)."""
    s = np.linspace(-1, 1, n)
    X, Z = np.meshgrid(s, s, indexing="ij")
    Y = np.cos(np.pi / 2 * np.clip(np.hypot(X, Z), 0, 1)) ** 2
    V = np.stack([X, Y, Z], -1).reshape(-1, 3)
    F = []
    for i in range(n - 1):
        for j in range(n - 1):
            a = i * n + j
            F += [[a, a + n, a + 1], [a + 1, a + n, a + n + 1]]
    return V, np.array(F)


def write_obj(path, V, F, extra=""):
    path.write_text("".join(f"v {a:.9g} {b:.9g} {c:.9g}\n" for a, b, c in V)
                    + "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in F) + extra)
    return path


def write_ply(path, V, F):
    head = (f"ply\nformat ascii 1.0\nelement vertex {len(V)}\nproperty float x\nproperty float y\n"
            f"property float z\nelement face {len(F)}\nproperty list uchar int vertex_indices\nend_header\n")
    path.write_text(head + "".join(f"{a:.9g} {b:.9g} {c:.9g}\n" for a, b, c in V)
                    + "".join(f"3 {a} {b} {c}\n" for a, b, c in F))
    return path


def write_stl(path, V, F):
    """Binary STL (what most tools write): every triangle carries its own three corners."""
    out = bytearray(80) + struct.pack("<I", len(F))
    for t in F:
        out += struct.pack("<12fH", 0, 0, 0, *V[t].reshape(-1), 0)
    path.write_bytes(bytes(out))
    return path


def placement(lift=1.0, amp=3.0):
    """Dome footprint 0.4 × 0.3 m centred at (0.5, ·, 0.3), rim ``lift`` cells above the surface."""
    T = np.diag([0.2, amp * H, 0.15, 1.0])
    T[:3, 3] = [0.5, 0.4 + lift * H, 0.3]
    return T


def edges(F):
    e = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    return np.unique(e, axis=0, return_counts=True)


def surface_distance(m, x, V):
    """Mean distance (cells) from points V (m) to the particles' level-set surface, and to the nearest particle."""
    phi = redistance(particle_levelset(m.grid, x), m.grid.dx)
    ls = float(np.abs(sample_trilinear(phi, V / m.grid.dx)).mean() / m.grid.dx)
    nn = float(torch.cdist(torch.as_tensor(V), x.double()).min(1).values.mean() / m.grid.dx)
    return ls, nn


# ------------------------------------------------------------------ cotangent Laplacian
def test_cotan_laplacian_on_a_grid_is_the_five_point_stencil():
    # right-isosceles triangles: axis edges have two 45° opposite angles (w = 1), diagonals 90° (w = 0)
    n = 5
    s = np.arange(n, dtype=float)
    X, Z = np.meshgrid(s, s, indexing="ij")
    V = np.stack([X, np.zeros_like(X), Z], -1).reshape(-1, 3)
    _, F = dome(n)
    L = cotan_laplacian(V, F).to_dense()
    i = 2 * n + 2                                                     # an interior vertex
    expect = torch.zeros(n * n, dtype=torch.float64)
    expect[[i - n, i + n, i - 1, i + 1]] = 0.25
    expect[i] = -1.0
    assert torch.allclose(L[i], expect, atol=1e-12)
    assert torch.allclose(L.sum(1), torch.zeros(n * n, dtype=torch.float64), atol=1e-12)
    off = L - torch.diag(torch.diag(L))
    assert bool((off >= 0).all())
    corner = 0                                                        # boundary: one triangle, both edges 45°
    assert torch.allclose(L[corner, [1, n]], torch.tensor([0.5, 0.5], dtype=torch.float64))


def test_cotan_laplacian_has_linear_precision_on_a_planar_mesh():
    from scipy.spatial import Delaunay

    rng = np.random.default_rng(1)
    P = rng.uniform(0, 1, (80, 2))
    tri = Delaunay(P)
    R = np.linalg.qr(rng.normal(size=(3, 3)))[0]                      # a rotated plane in 3D (still Delaunay:
    V = np.c_[P, np.zeros(len(P))] @ R.T                              # no negative weights to clip)
    L = cotan_laplacian(V, tri.simplices)
    boundary = np.unique(tri.convex_hull)
    inner = np.setdiff1d(np.arange(len(P)), boundary)
    LV = torch.sparse.mm(L, torch.as_tensor(V)).numpy()
    assert np.abs(LV[inner]).max() < 1e-12                             # Σ w_ij (x_j − x_i) = 0 for interior vertices
    assert np.abs(LV[boundary]).max() > 1e-3                           # boundary rows are one-sided
    Ld = L.to_dense()
    assert torch.allclose(Ld.sum(1), torch.zeros(len(P), dtype=torch.float64), atol=1e-12)


# ------------------------------------------------------------------ loading
def test_load_patch_places_and_remeshes_in_every_format(tmp_path):
    V0, F0 = dome(9)
    T = placement()
    out = {}
    for path in (write_obj(tmp_path / "dome.obj", V0, F0), write_ply(tmp_path / "dome.ply", V0, F0),
                 write_stl(tmp_path / "dome.stl", V0, F0)):
        V, F = load_patch(path, T, H)
        assert V.dtype == np.float64 and V.shape[1] == 3 and F.shape[1] == 3 and F.min() >= 0 and F.max() < len(V)
        assert np.allclose(V.min(0), [0.3, 0.4 + H, 0.15], atol=0.2 * H)       # world = T @ [v, 1]
        assert np.allclose(V.max(0), [0.7, 0.4 + 4 * H, 0.45], atol=0.2 * H)
        e, count = edges(F)
        length = np.linalg.norm(V[e[:, 0]] - V[e[:, 1]], axis=1)
        assert abs(length.mean() / H - 1) < 0.15 and count.max() <= 2   # ≈ h, manifold
        out[path.suffix] = len(V)
    assert max(out.values()) - min(out.values()) <= 0.1 * max(out.values()), out


def test_unusable_files_raise_patch_error(tmp_path):
    (tmp_path / "empty.obj").write_text("")
    (tmp_path / "notes.obj").write_text("this is a shopping list\nnot a mesh\n")
    (tmp_path / "notes.stl").write_text("this is a shopping list\nnot a mesh\n")
    (tmp_path / "cloud.ply").write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                                        "property float z\nend_header\n0 0 0\n1 0 0\n0 1 0\n")
    (tmp_path / "dome.txt").write_text("v 0 0 0\n")
    cases = {"empty.obj": "the file is empty", "notes.obj": "cannot read it as a mesh",
             "notes.stl": "cannot read it as a mesh", "cloud.ply": "no faces",
             "missing.obj": "no such file", "dome.txt": "unsupported mesh format"}
    for name, why in cases.items():
        with pytest.raises(PatchError, match=why) as e:
            load_patch(tmp_path / name, np.eye(4), H)
        assert isinstance(e.value, ValueError) and "\n" not in str(e.value) and name in str(e.value)
        print(f"\n{e.value}", end="")
    write_obj(tmp_path / "ok.obj", *dome(3))
    with pytest.raises(PatchError, match="affine"):
        load_patch(tmp_path / "ok.obj", np.ones((4, 4)), H)


# ------------------------------------------------------------------ shaping the surface
def test_patch_shapes_the_surface(tank, tmp_path):
    m, x, fr = tank
    V, F = load_patch(write_obj(tmp_path / "dome.obj", *dome(9)), placement(), H)
    ctl = patch_control(V, F, H)
    assert ctl.kind == "patch" and torch.allclose(ctl.points, torch.as_tensor(V) / H)
    before = surface_distance(m, x, V)
    res = edit_keyframe(m, x, [ctl], EditParams(), frame=fr)
    after = surface_distance(m, res.x, V)
    print(f"\npatch {len(V)} vertices: surface distance {before[0]:.2f} -> {after[0]:.2f} cells "
          f"(nearest particle {before[1]:.2f} -> {after[1]:.2f}); {res.report['iterations']} it, "
          f"solve {res.report['solve_ms']:.0f} ms; volume change {res.report['volume_change']:+.4f}")
    assert before[0] > 1.2
    assert after[0] <= 1.0 and after[1] <= 1.0


def test_dirty_mesh_is_cleaned_and_still_shapes_the_surface(tank, tmp_path):
    m, x, fr = tank
    V0, F0 = dome(3)                                  # 8 huge triangles (one per 8 × 6 cells of footprint)
    soup = V0[F0].reshape(-1, 3)                      # every triangle with its own copies of its corners
    Fs = np.arange(len(soup)).reshape(-1, 3)
    b, c = V0[1], V0[3]                               # an interior edge of the dome, shared by two triangles…
    fin = np.array([b, c, [-0.5, 2.5, -0.5]])         # …and a third, upright one on it: a non-manifold edge
    extra = np.array([[0, 0, 1], [0, 1, 2]])          # a degenerate face and a duplicate face
    Vd = np.concatenate([soup, fin])
    Fd = np.concatenate([Fs, len(soup) + np.arange(3)[None], extra])
    path = write_obj(tmp_path / "dirty.obj", Vd, Fd)
    assert edges(Fs)[1].max() == 1 and len(Vd) > len(np.unique(Vd, axis=0))   # as written, no edge is shared
    V, F = load_patch(path, placement(amp=1.5), H)
    e, count = edges(F)
    assert count.max() <= 2                                              # manifold after clean-up
    assert len(np.unique(V.round(9), axis=0)) == len(V)                 # no duplicate vertices
    assert len(np.unique(np.sort(F, 1), axis=0)) == len(F)               # no duplicate faces
    length = np.linalg.norm(V[e[:, 0]] - V[e[:, 1]], axis=1)
    assert length.max() < 2.5 * H and abs(length.mean() / H - 1) < 0.2  # the huge triangles are gone
    assert V[:, 1].max() < 0.4 + 2.6 * H                                 # the fin (4.75 cells up) is gone…
    assert len(V) > 80                                                  # …and not the dome under it
    res = edit_keyframe(m, x, [patch_control(V, F, H)], EditParams(), frame=fr)
    after = surface_distance(m, res.x, V)
    assert after[0] <= 1.0 and after[1] <= 1.0, after


def test_time_a_1500_vertex_patch_solve(tank, tmp_path):
    m, x, fr = tank
    # the dome remeshed at h/4.7: a patch of ~1500 control points (this tank has no room for
    # a 1500-vertex patch at spacing h); the time per LM iteration scales with the vertex count
    V, F = load_patch(write_obj(tmp_path / "dome.obj", *dome(9)), placement(), H / 4.7)
    ctl = patch_control(V, F, H)
    t0 = time.perf_counter()
    theta, rep = solve_controls(m, fr, [ctl], EditParams())
    dt = time.perf_counter() - t0
    r = rep.as_dict()
    print(f"\n{len(V)}-vertex patch: solve {dt:.2f} s, {r['iterations']} iterations "
          f"({dt / max(1, r['iterations']) * 1e3:.0f} ms each), objective {r['objective_before']:.1f} -> "
          f"{r['objective_after']:.1f}, {r['status']}")
    assert len(V) >= 1450 and r["objective_after"] < r["objective_before"]
