"""Tests for liquidctl.render, liquidctl.camera and liquidctl.images: camera model vs Open3D, frame images, PNG/mp4.

All rendering tests share one image size so that they reuse a single pooled
Open3D renderer (see liquidctl.render's module docstring).
"""

import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

o3d = pytest.importorskip("open3d")
from liquidctl import camera as C  # noqa: E402
from liquidctl import images as I  # noqa: E402
from liquidctl import render as R  # noqa: E402
from liquidctl.surface import liquid_mesh_3d, liquid_region_2d, signed_volume  # noqa: E402

W, H = 320, 180  # every rendering test uses this size (one pooled renderer)


# ---------------------------------------------------------------------- helpers


def sphere_sdf_grid(n, size, center, radius):
    """Cell-centred SDF of a sphere: (nx, ny, nz) metres, negative inside."""
    n = np.asarray(n)
    dx = size[0] / n[0]
    axes = [(np.arange(k) + 0.5) * dx for k in n]
    g = np.stack(np.meshgrid(*axes, indexing="ij"), -1)
    return np.linalg.norm(g - np.asarray(center), axis=-1) - radius, dx


def points_in_sphere(rng, count, center, radius):
    d = rng.normal(size=(count, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = radius * rng.random(count) ** (1 / 3)
    return np.asarray(center) + d * r[:, None]


def is_blue(img):
    """(H, W) bool: pixels clearly blue (liquid), not grey/white/black."""
    r, g, b = (img[..., i].astype(int) for i in range(3))
    return (b > r + 50) & (b >= g)


def disc_mask(center_uv, radius_px, shape):
    v, u = np.mgrid[0 : shape[0], 0 : shape[1]]
    return (u - center_uv[0]) ** 2 + (v - center_uv[1]) ** 2 <= radius_px**2


def projected_radius(cam, center, radius):
    """Apparent radius in pixels of a sphere whose centre projects near the
    image centre (f * r / depth)."""
    _, _, fwd = cam.basis()
    depth = float((np.asarray(center) - np.asarray(cam.eye)) @ fwd)
    return cam.focal_px * radius / depth


# ---------------------------------------------------------------------- camera


def test_project_basic_geometry():
    cam = C.Camera(eye=(0, 0, 5), target=(0, 0, 0), up=(0, 1, 0), fov_deg=60, width=W, height=H)
    uv = C.project(cam, np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 6]], float))
    cx, cy = W / 2 - 0.5, H / 2 - 0.5
    f = 0.5 * H / np.tan(np.radians(30))
    np.testing.assert_allclose(uv[0], [cx, cy])
    np.testing.assert_allclose(uv[1], [cx + f / 5, cy])  # +x is right
    np.testing.assert_allclose(uv[2], [cx, cy - f / 5])  # +y is up (v down)
    assert np.all(np.isnan(uv[3]))  # behind the camera
    assert C.project(cam, np.zeros(3)).shape == (2,)


def test_project_matches_open3d_marker():
    """Bright unlit marker spheres on black: lit-pixel centroid == project().

    Post-processing off gives Open3D's exact projection; with it on (as
    FrameRenderer renders) Filament jitters frames by a fraction of a pixel,
    so there the centroid is averaged over a few frames.
    """
    cam = C.Camera(eye=(2.2, 1.6, 3.1), target=(0.4, 0.3, 0.5), up=(0, 1, 0),
                   fov_deg=50, width=W, height=H)
    right, up, fwd = cam.basis()
    # markers near the centre and towards all four image corners: a
    # horizontal/vertical fov mix-up or a half-pixel offset would show here
    depth = 3.0
    tan = np.tan(np.radians(cam.fov_deg) / 2)
    offsets = [(0, 0), (0.7, 0.6), (-0.7, -0.6), (0.7, -0.6), (-0.7, 0.6)]
    renderer = R._scratch(W, H)
    sc = renderer.scene
    sc.set_background([0, 0, 0, 1])
    mat = o3d.visualization.rendering.MaterialRecord()
    mat.shader = "defaultUnlit"
    mat.base_color = (1.0, 1.0, 1.0, 1.0)

    def centroid():
        lum = R._render_image(renderer).astype(float).mean(-1)
        lit = lum > 0.5 * lum.max()
        assert lum.max() > 100 and 5 < lit.sum() < 2000
        v, u = np.nonzero(lit)
        return np.array([u.mean(), v.mean()])

    try:
        for ox, oy in offsets:
            p = (np.asarray(cam.eye) + depth * fwd
                 + ox * depth * tan * (W / H) * right + oy * depth * tan * up)
            sphere = o3d.geometry.TriangleMesh.create_sphere(radius=0.06, resolution=24)
            sphere.translate(p)
            sc.clear_geometry()
            sc.add_geometry("marker", R._tensor_mesh(np.asarray(sphere.vertices),
                                                     np.asarray(sphere.triangles)), mat)
            R._apply_camera(renderer, cam, 0.1, 20.0)
            want = C.project(cam, p)
            sc.view.set_post_processing(False)
            exact = centroid()
            assert np.linalg.norm(exact - want) < 0.25, (ox, oy, exact, want)
            sc.view.set_post_processing(True)
            jittered = np.mean([centroid() for _ in range(4)], axis=0)
            assert np.linalg.norm(jittered - want) < 1.5, (ox, oy, jittered, want)
    finally:
        sc.view.set_post_processing(True)
        R._scratch(W, H)


def test_default_camera_frames_domain():
    size3 = np.array([2.0, 1.0, 1.0])
    cam = C.default_camera(3, size3, W, H)
    corners = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)]) * size3
    uv = C.project(cam, corners)
    assert np.all(uv[:, 0] > 0) and np.all(uv[:, 0] < W - 1)
    assert np.all(uv[:, 1] > 0) and np.all(uv[:, 1] < H - 1)
    # fills most of the frame, and is a 3/4 view (all three axes foreshortened)
    assert np.ptp(uv[:, 0]) > 0.7 * W or np.ptp(uv[:, 1]) > 0.7 * H
    d = np.asarray(cam.eye) - np.asarray(cam.target)
    assert np.all(d > 0) and cam.up == (0.0, 1.0, 0.0)

    cam2 = C.default_camera(2, [2.0, 1.0], W, H)
    uv2 = C.project(cam2, np.array([[0, 0, 0], [2, 0, 0], [2, 1, 0], [0, 1, 0]], float))
    assert np.all(uv2[:, 0] > 0) and np.all(uv2[:, 0] < W - 1)
    assert np.all(uv2[:, 1] > 0) and np.all(uv2[:, 1] < H - 1)
    # straight on: the rectangle projects to an axis-aligned, centred rectangle
    np.testing.assert_allclose(uv2[0, 1], uv2[1, 1], atol=1e-9)
    np.testing.assert_allclose(uv2[0, 0], uv2[3, 0], atol=1e-9)
    np.testing.assert_allclose(uv2.mean(0), [W / 2 - 0.5, H / 2 - 0.5], atol=1e-6)


# ---------------------------------------------------------------------- frames


@pytest.fixture(scope="module")
def blob3d():
    size = np.array([1.0, 1.0, 1.0])
    center, radius = np.array([0.5, 0.5, 0.5]), 0.2
    phi, dx = sphere_sdf_grid((32, 32, 32), size, center, radius)
    x = points_in_sphere(np.random.default_rng(0), 6000, center, radius)
    return size, center, radius, phi, dx, x


def check_blob_image(img, cam, center, radius, background_blue_frac=0.005):
    assert img.shape == (H, W, 3) and img.dtype == np.uint8
    c_uv = C.project(cam, center)
    r_px = projected_radius(cam, center, radius)
    blue = is_blue(img)
    inner = disc_mask(c_uv, 0.6 * r_px, blue.shape)
    outer = ~disc_mask(c_uv, 1.3 * r_px, blue.shape)
    assert blue[inner].mean() > 0.95, "liquid should cover the sphere's projection"
    assert blue[outer].mean() < background_blue_frac, "no liquid outside the sphere"
    return blue, r_px


def test_surface_mesh_is_closed_and_outward(blob3d):
    size, center, radius, phi, dx, x = blob3d
    verts, tris = liquid_mesh_3d(phi, dx)
    assert verts.shape[1] == 3 and tris.shape[1] == 3
    # world coordinates: vertices on the sphere, to within a fraction of a cell
    dist = np.linalg.norm(verts - center, axis=1)
    assert np.abs(dist - radius).max() < 0.25 * dx
    # outward winding: positive enclosed volume close to the sphere's
    vol = signed_volume(verts, tris)
    assert abs(vol / (4 / 3 * np.pi * radius**3) - 1) < 0.05
    # liquid touching the walls still gives a closed surface ending at the wall
    y = (np.arange(phi.shape[1]) + 0.5) * dx
    slab = np.broadcast_to((y - 0.3).reshape(1, -1, 1), phi.shape)  # water below y = 0.3
    sv, st = liquid_mesh_3d(np.ascontiguousarray(slab), dx)
    assert sv.min(0) == pytest.approx([0, 0, 0], abs=1e-6)
    assert sv.max(0) == pytest.approx([1, 0.3, 1], abs=1e-6)
    assert signed_volume(sv, st) == pytest.approx(0.3, rel=1e-2)  # corners chamfered


def test_render_3d_surface_blob(blob3d):
    size, center, radius, phi, dx, x = blob3d
    fr = R.FrameRenderer(3, size, mode="surface", width=W, height=H)
    img = fr.render(x, phi, dx)
    blue, r_px = check_blob_image(img, fr.camera, center, radius)
    # silhouette area close to the projected disc (sphere is near the centre)
    assert 0.75 < blue.sum() / (np.pi * r_px**2) < 1.3
    # away from the liquid the image is the plain background
    bg = np.round(np.asarray(img[2, 2], float))
    corner = img[:10, :10].reshape(-1, 3).astype(float)
    assert np.abs(corner - bg).max() <= 2
    assert not is_blue(img[:10, :10]).any()
    # the domain wireframe is drawn: some dark pixels on the box's projected edges
    dark = img.astype(int).sum(-1) < 0.6 * bg.sum()
    assert dark.sum() > 100


def test_render_3d_particles_blob(blob3d):
    size, center, radius, phi, dx, x = blob3d
    v = np.random.default_rng(1).normal(size=x.shape)
    fr = R.FrameRenderer(3, size, mode="particles", width=W, height=H)
    img = fr.render(x, v=v)
    check_blob_image(img, fr.camera, center, radius)


def test_shared_renderer_rebuilds_scene(blob3d):
    """Two FrameRenderers of one size share an Open3D renderer; each frame
    must only show its own scene."""
    size, center, radius, phi, dx, x = blob3d
    a = R.FrameRenderer(3, size, mode="surface", width=W, height=H)
    solid = o3d.geometry.TriangleMesh.create_box(0.2, 0.2, 0.2).translate((0.05, 0.0, 0.7))
    b = R.FrameRenderer(3, size, mode="surface", width=W, height=H,
                        solid_mesh=(np.asarray(solid.vertices), np.asarray(solid.triangles)))
    first = a.render(x, phi, dx)
    with_solid = b.render(x, phi, dx)
    again = a.render(x, phi, dx)
    # same scene again (up to sub-pixel frame jitter on edges)
    changed = np.abs(first.astype(int) - again.astype(int)).max(-1) > 30
    assert changed.mean() < 0.01
    # the grey solid shows only in b's image
    diff = np.abs(with_solid.astype(int) - first.astype(int)).sum(-1) > 30
    uv = C.project(b.camera, np.asarray(solid.get_center()))
    assert diff[int(round(uv[1])), int(round(uv[0]))]
    px = with_solid[int(round(uv[1])), int(round(uv[0]))].astype(int)
    assert np.ptp(px) < 30 and not is_blue(px[None, None])[0, 0]


def _own_process(code: str, done: str):
    """Run ``code`` in a fresh interpreter at the repository's root (Open3D renderers of another size, or
    one outside the module's pool, must not share this process); it must exit 0 having printed ``done``."""
    import subprocess

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    run = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0 and done in run.stdout, run.stderr[-2000:]
    return run


def test_two_image_sizes_in_one_process_exit_cleanly():
    """A process that renders at two sizes, and goes back to the first, exits 0 (it died with SIGABRT
    at exit when two Open3D renderers existed) and draws the first size's frame as before."""
    code = (
        "import numpy as np, sys\n"
        "from liquidctl import render as R\n"
        "x = np.random.default_rng(0).random((200, 3)) * 0.5 + 0.25\n"
        "a = R.FrameRenderer(3, [1.0, 1.0, 1.0], mode='particles', width=96, height=64)\n"
        "first = a.render(x)\n"
        "with R.FrameRenderer(2, [1.0, 1.0], mode='particles', width=64, height=48) as b:\n"
        "    small = b.render(x[:, :2])\n"
        "again = a.render(x)\n"
        "a.close()\n"
        "changed = (np.abs(first.astype(int) - again.astype(int)).max(-1) > 30).mean()\n"
        "assert small.shape == (48, 64, 3) and first.shape == (64, 96, 3) and changed < 0.01, changed\n"
        "assert (first.max(-1) > 100).sum() > 20\n"
        "print('drawn')\n"
    )
    run = _own_process(code, "drawn")
    assert "Precondition" not in run.stderr


def test_render_2d_frame():
    size = np.array([2.0, 1.0])
    n = (64, 32)
    dx = size[0] / n[0]
    axes = [(np.arange(k) + 0.5) * dx for k in n]
    gx, gy = np.meshgrid(*axes, indexing="ij")
    # dam-break column touching the left wall and the floor
    phi = np.maximum(gx - 0.6, gy - 0.5)
    rng = np.random.default_rng(2)
    x = rng.random((4000, 2)) * [0.6, 0.5]
    cam = C.default_camera(2, size, W, H)

    def uv(p):
        return C.project(cam, np.array([[p[0], p[1], 0.0]]))[0]

    inside = [uv((0.3, 0.25)), uv((0.05, 0.05)), uv((0.55, 0.45))]
    outside = [uv((1.4, 0.5)), uv((0.3, 0.8)), uv((1.8, 0.1))]
    for mode in ("surface", "particles"):
        fr = R.FrameRenderer(2, size, mode=mode, width=W, height=H)
        img = fr.render(x, phi if mode == "surface" else None, dx,
                        v=rng.normal(size=x.shape) if mode == "particles" else None)
        assert img.shape == (H, W, 3) and img.dtype == np.uint8
        blue = is_blue(img)
        for p in inside:
            j, i = int(round(p[0])), int(round(p[1]))
            assert blue[i - 2 : i + 3, j - 2 : j + 3].mean() > 0.5, (mode, p)
        for p in outside:
            j, i = int(round(p[0])), int(round(p[1]))
            assert not blue[i - 3 : i + 4, j - 3 : j + 4].any(), (mode, p)
        if mode == "surface":
            # the filled region's edge sits at x = 0.6 m: check a row through it
            row = int(round(uv((0.3, 0.25))[1]))
            cols = np.nonzero(blue[row])[0]
            assert abs(cols.max() - uv((0.6, 0.25))[0]) < 2.0


def test_surface_without_crossing_and_bad_input(blob3d):
    size, center, radius, phi, dx, x = blob3d
    fr = R.FrameRenderer(3, size, width=W, height=H)
    empty = fr.render(np.zeros((0, 3)), np.ones_like(phi), dx)  # no liquid at all
    assert not is_blue(empty).any()
    with pytest.raises(ValueError):
        fr.render(np.zeros((5, 2)), phi, dx)
    with pytest.raises(ValueError):
        R.FrameRenderer(3, size, mode="voxels")


# ---------------------------------------------------------------------- files


def test_write_png_roundtrip(tmp_path):
    rng = np.random.default_rng(3)
    img = rng.integers(0, 256, size=(37, 53, 3), dtype=np.uint8)
    path = tmp_path / "frame.png"
    I.write_png(path, np.zeros_like(img))  # overwrite an existing file
    I.write_png(path, img)
    back = np.asarray(o3d.io.read_image(str(path)))
    np.testing.assert_array_equal(back, img)
    assert os.listdir(tmp_path) == ["frame.png"]  # no temp file left behind
    umask = os.umask(0)
    os.umask(umask)
    assert (path.stat().st_mode & 0o777) == 0o666 & ~umask  # not mkstemp's 0600
    with pytest.raises(ValueError):
        I.write_png(tmp_path / "bad.png", img.astype(np.float32))
    assert os.listdir(tmp_path) == ["frame.png"]


def test_write_mp4_roundtrip(tmp_path):
    import imageio_ffmpeg

    h, w, n = 47, 65, 12  # odd on purpose: padded to even for yuv420p

    def frames():
        for k in range(n):
            img = np.zeros((h, w, 3), np.uint8)
            img[..., 2] = 40 + 15 * k
            img[:, : w // 2, 0] = 200
            yield img

    path = tmp_path / "clip.mp4"
    assert I.write_mp4(path, frames(), fps=24) == n
    assert path.exists() and path.stat().st_size > 0
    assert os.listdir(tmp_path) == ["clip.mp4"]
    nframes, secs = imageio_ffmpeg.count_frames_and_secs(str(path))
    assert nframes == n
    assert abs(secs - n / 24) < 0.1
    reader = imageio_ffmpeg.read_frames(str(path))
    meta = next(reader)
    assert tuple(meta["size"]) == (w + 1, h + 1)
    last = None
    for raw in reader:
        last = np.frombuffer(raw, np.uint8).reshape(h + 1, w + 1, 3)
    assert abs(int(last[h // 2, 3 * w // 4, 2]) - (40 + 15 * (n - 1))) < 12
    assert int(last[h // 2, w // 4, 0]) > 170


def test_write_mp4_errors_leave_no_file(tmp_path):
    with pytest.raises(ValueError):
        I.write_mp4(tmp_path / "none.mp4", [], fps=30)
    mixed = [np.zeros((16, 16, 3), np.uint8), np.zeros((8, 8, 3), np.uint8)]
    with pytest.raises(ValueError):
        I.write_mp4(tmp_path / "mixed.mp4", mixed, fps=30)
    assert os.listdir(tmp_path) == []


def test_2d_surface_stays_inside_the_domain():
    """A liquid touching the side walls with a sloped surface: no triangle pokes past a wall
    (the diagonal edges of marching triangles crossed zero beyond it: white-and-blue slivers)."""
    nx, ny, dx = 24, 16, 0.05
    i, j = np.meshgrid(np.arange(nx) + 0.5, np.arange(ny) + 0.5, indexing="ij")
    phi = (j - 6.0 - 0.4 * i - 1.5 * np.sin(i)) * dx          # a wavy, sloped surface meeting both walls
    verts, tris = liquid_region_2d(phi, dx)
    assert verts[:, 0].min() >= 0 and verts[:, 0].max() <= nx * dx + 1e-12
    assert verts[:, 1].min() >= 0 and verts[:, 1].max() <= ny * dx + 1e-12
    a, b = verts[tris[:, 1], :2] - verts[tris[:, 0], :2], verts[tris[:, 2], :2] - verts[tris[:, 0], :2]
    area = 0.5 * np.abs(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]).sum()
    assert area == pytest.approx(dx * dx * (phi < 0).sum(), rel=0.05)


def test_2d_region_exact_for_a_linear_level_set():
    """A flat surface at y = 0.3 m (between cell centres) in a 1.2 x 0.8 m box: phi is linear, so the clipped
    region is the rectangle [0, 1.2] x [0, 0.3] (the walls half a cell past the last centres) less, at each of
    its four corners on a wall, the half of the quarter cell that the mirror pad cuts off (a triangle of legs
    dx/2: dx²/8), every triangle counter-clockwise seen from +z; a disc's area is πr² to first order."""
    nx, ny, dx = 24, 16, 0.05
    i, j = np.meshgrid(np.arange(nx) + 0.5, np.arange(ny) + 0.5, indexing="ij")
    verts, tris = liquid_region_2d(j * dx - 0.3, dx)
    assert verts.shape[1] == 3 and tris.dtype == np.int32 and (verts[:, 2] == 0).all()
    a, b = verts[tris[:, 1], :2] - verts[tris[:, 0], :2], verts[tris[:, 2], :2] - verts[tris[:, 0], :2]
    signed = 0.5 * (a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])
    assert (signed > 0).all()
    assert signed.sum() == pytest.approx(1.2 * 0.3 - 4 * dx * dx / 8, abs=1e-12)
    assert verts[:, 1].max() == pytest.approx(0.3, abs=1e-12) and verts[:, 0].max() == pytest.approx(1.2)
    r = 0.25
    verts, tris = liquid_region_2d(np.hypot(i * dx - 0.6, j * dx - 0.4) - r, dx)
    a, b = verts[tris[:, 1], :2] - verts[tris[:, 0], :2], verts[tris[:, 2], :2] - verts[tris[:, 0], :2]
    assert 0.5 * (a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]).sum() == pytest.approx(np.pi * r * r, rel=0.01)
    assert liquid_region_2d(np.ones((8, 8)), dx) is None


def test_render_draws_moving_solids_at_each_frames_pose(tmp_path):
    """`liquidctl render` of a scene whose box translates at 0.3 m/s: in frame 6 (0.2 s) the grey box
    stands 0.06 m right of where frame 0 drew it (to half a cell: 2D solids are drawn cell by cell)."""
    from liquidctl.render_sequence import render_sequence
    from liquidctl.simulate import simulate
    from sim.scene import parse_scene

    scene = parse_scene({"dim": 2, "size": [1.0, 1.0], "resolution": 32, "fps": 30, "frames": 7,
                         "liquid": [{"box": {"min": [0.0, 0.0], "max": [0.3, 0.3]}}],
                         "solid": [{"box": {"min": [0.5, 0.4], "max": [0.7, 0.6]},
                                    "motion": {"translate": {"velocity": [0.3, 0.0]}}}]}, "moving.toml")
    seq = simulate(scene, tmp_path / "seq")
    cam = C.default_camera(2, [1.0, 1.0], W, H)
    centre = []
    import imageio.v3 as iio

    render_sequence(seq, tmp_path / "frames", range(7), camera=cam)       # one renderer, posed per frame
    for k in (0, 6):
        img = iio.imread(tmp_path / "frames" / f"{k:06d}.png").astype(int)
        r, g, b = img[..., 0], img[..., 1], img[..., 2]
        grey = (abs(r - g) < 12) & (abs(g - b) < 12) & (r > 90) & (r < 200)
        (u0, v0), (u1, v1) = C.project(cam, np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]))
        inner = grey[int(v0) + 4:int(v1) - 4, int(u0) + 4:int(u1) - 4]   # the solid, not the domain's outline
        centre.append(np.argwhere(inner)[:, 1].mean())
    px_per_m = u1 - u0
    assert abs((centre[1] - centre[0]) / px_per_m - 0.3 * 6 / 30) < 0.5 / 32


def test_window_3d_materials_draw_the_same_without_shadow_and_ao_passes():
    """The editor's 3D view turns off Filament's shadow and ambient-occlusion passes (gui.display: they
    cost lavapipe frame time for nothing): each of its 3D materials draws the same image with and
    without them."""
    code = (
        "import numpy as np, open3d as o3d\n"
        "from open3d.visualization import rendering\n"
        "from gui import scene_view as sv\n"
        "r = rendering.OffscreenRenderer(160, 120)\n"
        "r.scene.set_background(sv.background())\n"
        "r.scene.set_lighting(rendering.Open3DScene.LightingProfile.NO_SHADOWS, np.array([-0.35, -1, -0.55], np.float32))\n"
        "m = o3d.geometry.TriangleMesh.create_sphere(0.3, 40); m.compute_vertex_normals()\n"
        "v = r.scene.view; v.set_post_processing(False)\n"
        "def draw(on):\n"
        "    v.set_shadowing(on); v.set_ambient_occlusion(on); r.render_to_image()\n"
        "    return np.asarray(r.render_to_image()).astype(int)\n"
        "for name, mat in sv.materials(3).items():\n"
        "    r.scene.clear_geometry(); r.scene.add_geometry('m', m, mat)\n"
        "    r.setup_camera(30, np.zeros(3, np.float32), np.array([0, 0, 2], np.float32), np.array([0, 1, 0], np.float32))\n"
        "    a, b = draw(True), draw(False)\n"
        "    bg = (np.abs(a - a[0, 0]).sum(-1) > 30).mean()\n"
        "    assert bg > 0.05 and np.abs(a - b).max() <= 2, (name, bg, np.abs(a - b).max())\n"
        "print('same')\n"
    )
    _own_process(code, "same")
