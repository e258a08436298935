import math

import pytest
import torch

from sim.solids import Shape, Solids, r_intersection, r_union


def pts(*p):
    return torch.tensor(p, dtype=torch.float64)


def test_primitives_exact_distance():
    box = Shape("box", {"min": [0.0, 0.0], "max": [1.0, 2.0]})
    assert torch.allclose(box.sdf(pts([0.5, 1.0], [2.0, 1.0], [2.0, 3.0])), pts(-0.5, 1.0, math.sqrt(2)))
    sph = Shape("sphere", {"center": [0.0, 0.0, 0.0], "radius": 1.0})
    assert torch.allclose(sph.sdf(pts([0.0, 0.0, 3.0], [0.0, 0.5, 0.0])), pts(2.0, -0.5))
    cyl = Shape("cylinder", {"center": [0.0, 0.0, 0.0], "radius": 1.0, "axis": 1, "height": 2.0})
    assert torch.allclose(cyl.sdf(pts([3.0, 0.0, 0.0], [0.0, 5.0, 0.0], [0.0, 0.0, 0.0])), pts(2.0, 4.0, -1.0))
    hs = Shape("halfspace", {"normal": [0.0, 2.0], "point": [0.0, 1.0]})
    assert torch.allclose(hs.sdf(pts([5.0, 3.0], [0.0, 0.0])), pts(2.0, -1.0))


def test_r_functions_match_paper_formula_and_alpha_one_is_min_max():
    a, b = pts(0.3, -0.2, 1.0), pts(-0.1, 0.4, 2.0)
    alpha = 0.6
    expect = (a + b - torch.sqrt(a * a + b * b - 2 * alpha * a * b)) / (1 + alpha)
    assert torch.allclose(r_union(a, b, alpha), expect)
    assert torch.allclose(r_union(a, b, 1.0), torch.minimum(a, b))
    assert torch.allclose(r_intersection(a, b, 1.0), torch.maximum(a, b))
    # the zero set is that of the exact union/intersection for any alpha
    assert float(r_union(pts(0.0), pts(0.7), alpha)) == 0.0


def test_csg_difference_and_sign():
    notch = Shape("difference", {}, [Shape("box", {"min": [0.0, 0.0], "max": [2.0, 1.0]}),
                                     Shape("sphere", {"center": [1.0, 1.0], "radius": 0.5})])
    s = notch.sdf(pts([0.2, 0.2], [1.0, 0.9], [3.0, 0.5]))
    assert s[0] < 0 and s[1] > 0 and s[2] > 0


def test_walls_are_solids_and_push_out_never_leaves_particles_inside():
    torch.manual_seed(1)
    solids = Solids([Shape("sphere", {"center": [0.5, 0.5], "radius": 0.2})], [1.0, 1.0])
    x_safe = torch.tensor([[0.5, 0.9]]).repeat(500, 1)
    x = torch.rand(500, 2) * 1.2 - 0.1
    v = torch.randn(500, 2)
    x2, _ = solids.push_out(x, v, x_safe, margin=1e-3, h=1e-3)
    assert bool((solids.sdf(x2) >= 0).all())
    moved = (x2 - x).norm(dim=1) > 0
    assert bool((solids.sdf(x[~moved]) >= 1e-3).all())


def test_push_out_leaves_its_inputs_unless_in_place():
    torch.manual_seed(2)
    solids = Solids([Shape("sphere", {"center": [0.5, 0.5], "radius": 0.2})], [1.0, 1.0])
    x, v = torch.rand(300, 2), torch.randn(300, 2)
    x_safe = torch.tensor([[0.5, 0.9]]).repeat(300, 1)
    x0, v0 = x.clone(), v.clone()
    x2, v2 = solids.push_out(x, v, x_safe, margin=1e-3, h=1e-3)
    assert torch.equal(x, x0) and torch.equal(v, v0) and not torch.equal(x2, x0)
    x3, v3 = solids.push_out(x, v, x_safe, margin=1e-3, h=1e-3, in_place=True)
    assert x3 is x and v3 is v and torch.equal(x3, x2) and torch.equal(v3, v2)


def test_compiled_tree_with_batched_boxes_equals_folding_its_children_one_by_one():
    """Sibling boxes are evaluated in one batch; the fold keeps the children's order (the smooth R-functions
    are not associative), so the tree equals its children's distances combined by hand."""
    torch.manual_seed(3)
    boxes = [Shape("box", {"min": [0.1 * k, 0.2, 0.0], "max": [0.1 * k + 0.3, 0.6, 0.5]}) for k in range(3)]
    ball = Shape("sphere", {"center": [0.5, 0.5, 0.5], "radius": 0.2})
    kids = [boxes[0], ball, boxes[1], boxes[2]]
    x = torch.rand(257, 3, dtype=torch.float64)
    alpha = 0.6
    for kind, combine, sign in (("union", r_union, 1.0), ("intersection", r_intersection, 1.0),
                                ("difference", r_intersection, -1.0)):
        tree = Shape(kind, {}, kids)
        vals = [k.sdf(x, alpha) for k in kids]
        want = vals[0]
        for v in vals[1:]:
            want = combine(want, sign * v, alpha)
        assert torch.allclose(tree.sdf(x, alpha), want, rtol=0, atol=1e-15), kind
        # compiled once per dtype: a float32 query after the float64 one is answered in float32
        got32 = tree.sdf(x.float(), alpha)
        assert got32.dtype == torch.float32 and torch.allclose(got32.double(), want, atol=1e-6)


def test_a_queried_tree_still_pickles():
    """Solids travel to Dask workers and processes: the compiled closures are not part of a shape's state."""
    import pickle

    tree = Shape("difference", {}, [Shape("box", {"min": [0.0, 0.0], "max": [2.0, 1.0]}),
                                    Shape("sphere", {"center": [1.0, 1.0], "radius": 0.5})])
    x = pts([0.2, 0.2], [1.0, 0.9])
    want = tree.sdf(x)
    copy = pickle.loads(pickle.dumps(tree))
    assert copy == tree and torch.equal(copy.sdf(x), want)


def _trees():
    """Nested CSG trees of every operator and primitive (2D): a notched bar, a ring with a spoke, a lens."""
    box = lambda lo, hi: Shape("box", {"min": lo, "max": hi})
    ball = lambda c, r: Shape("sphere", {"center": c, "radius": r})
    ring = Shape("difference", {}, [ball([0.5, 0.5], 0.3), ball([0.5, 0.5], 0.2), box([0.45, 0.0], [0.55, 0.5])])
    spoke = Shape("union", {}, [ring, box([0.45, 0.2], [0.55, 0.8])])
    notch = Shape("difference", {}, [box([0.1, 0.1], [0.9, 0.3]),
                                     Shape("intersection", {}, [ball([0.5, 0.3], 0.15), box([0.3, 0.2], [0.7, 0.35])])])
    lens = Shape("intersection", {}, [ball([0.4, 0.5], 0.3), ball([0.6, 0.5], 0.3),
                                      Shape("halfspace", {"normal": [0.0, -1.0], "point": [0.0, 0.7]})])
    return [spoke, notch, lens, Shape("union", {}, [spoke, notch, lens])]


def test_the_lipschitz_bound_holds_outside_and_anywhere():
    """|sdf(x) − sdf(y)| ≤ L |x − y| on close pairs: with the outside bound where both ends are outside (what
    Model.near_solids relies on), with the anywhere bound everywhere. A union of exact distances is
    1-Lipschitz outside, and the bound says exactly that."""
    g = torch.Generator().manual_seed(5)
    x = torch.rand(200_000, 2, dtype=torch.float64, generator=g)
    y = x + (torch.rand(x.shape, dtype=torch.float64, generator=g) - 0.5) * 2e-3
    for alpha in (0.6, 0.2):
        for tree in _trees():
            a, b = tree.sdf(x, alpha), tree.sdf(y, alpha)
            slope = (a - b).abs() / (x - y).norm(dim=1)
            out = (a >= 0) & (b >= 0)
            L_out, L_any = tree.lipschitz(alpha, True), tree.lipschitz(alpha, False)
            assert float(slope[out].max()) <= L_out * (1 + 1e-6) and float(slope.max()) <= L_any * (1 + 1e-6)
    bars = Shape("union", {}, [Shape("box", {"min": [0.1, 0.1], "max": [0.4, 0.3]}),
                               Shape("sphere", {"center": [0.6, 0.6], "radius": 0.2})])
    a, b = bars.sdf(x), bars.sdf(y)
    out = (a >= 0) & (b >= 0)
    assert bars.lipschitz() == 1.0 and 0.99 < float(((a - b).abs() / (x - y).norm(dim=1))[out].max()) <= 1 + 1e-6


def test_interior_box_holds_every_inside_point_and_inside_is_the_sign_of_sdf():
    """Shape.interior_box: the primitives' own boxes, the Boolean bounds of the combines (exact for the
    R-functions, whose sign is the Boolean one's); Shape.inside, which runs the CSG in that box only,
    equals sdf < 0 on every point of every tree."""
    box = Shape("box", {"min": [0.1, 0.2], "max": [0.4, 0.3]})
    ball = Shape("sphere", {"center": [0.6, 0.5], "radius": 0.2})
    can = Shape("cylinder", {"center": [0.5, 0.5, 0.5], "axis": 1, "radius": 0.1, "height": 0.4})
    assert box.interior_box() == ([0.1, 0.2], [0.4, 0.3])
    assert ball.interior_box() == (pytest.approx([0.4, 0.3]), pytest.approx([0.8, 0.7]))
    assert can.interior_box() == (pytest.approx([0.4, 0.3, 0.4]), pytest.approx([0.6, 0.7, 0.6]))
    assert Shape("union", {}, [box, ball]).interior_box() == (pytest.approx([0.1, 0.2]), pytest.approx([0.8, 0.7]))
    assert Shape("intersection", {}, [box, ball]).interior_box() == (pytest.approx([0.4, 0.3]),
                                                                      pytest.approx([0.4, 0.3]))
    assert Shape("difference", {}, [ball, box]).interior_box() == ball.interior_box()
    half = Shape("halfspace", {"normal": [0.0, 1.0], "point": [0.0, 0.5]})
    assert half.interior_box() is None and Shape("union", {}, [box, half]).interior_box() is None
    assert Shape("intersection", {}, [half, box]).interior_box() == box.interior_box()
    x = torch.rand(100_000, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    for alpha in (0.6, 0.2):
        for tree in _trees() + [box, ball]:
            inside = tree.sdf(x, alpha) < 0
            assert torch.equal(tree.inside(x, alpha), inside) and bool(inside.any())
            b = tree.interior_box()
            if b is not None:
                lo, hi = torch.tensor(b[0], dtype=x.dtype), torch.tensor(b[1], dtype=x.dtype)
                assert bool(((x[inside] >= lo) & (x[inside] <= hi)).all())


def test_inside_agrees_with_sdf_an_ulp_either_side_of_every_face_in_float32():
    """The sdf of a box works from its rounded centre and half extent, so a float32 point one step
    outside a face can read sdf < 0 (a particle on a source's or sink's face): Shape.inside widens its
    box by a few ulps and still answers exactly as the sdf does."""
    g = torch.Generator().manual_seed(7)
    shapes = [Shape("box", {"min": [0.0011428193144282783, 0.0, 0.2], "max": [0.13065914898912295, 1.0, 0.7]}),
              Shape("cylinder", {"center": [0.31, 0.52, 0.47], "axis": 2, "radius": 0.123, "height": 0.377}),
              Shape("sphere", {"center": [0.333, 0.417, 0.5], "radius": 0.0917})]
    for shape in shapes:
        lo, hi = (torch.tensor(b, dtype=torch.float32) for b in shape.interior_box())
        pts = []
        for a in range(3):
            for face in (lo[a], hi[a]):
                p = lo + (hi - lo) * torch.rand(2000, 3, generator=g)
                for direction in (-1.0, 1.0):
                    q = p.clone()
                    q[:, a] = torch.nextafter(face.expand(2000), torch.tensor(direction * 10.0))
                    pts.append(q)
                q = p.clone()
                q[:, a] = face
                pts.append(q)
        x = torch.cat(pts)
        assert torch.equal(shape.inside(x), shape.sdf(x) < 0)


def _trees3():
    """3D trees of every primitive and operator, cylinders with and without a height among them."""
    box = lambda lo, hi: Shape("box", {"min": lo, "max": hi})
    tub = Shape("difference", {}, [box([0.1, 0.1, 0.1], [0.9, 0.6, 0.9]), box([0.2, 0.2, 0.2], [0.8, 0.9, 0.8]),
                                   Shape("cylinder", {"center": [0.5, 0.5, 0.5], "radius": 0.1, "axis": 0})])
    tower = Shape("union", {}, [Shape("cylinder", {"center": [0.3, 0.4, 0.6], "radius": 0.12, "axis": 1,
                                                   "height": 0.5}),
                                Shape("intersection", {}, [Shape("sphere", {"center": [0.3, 0.7, 0.6], "radius": 0.15}),
                                                           Shape("halfspace", {"normal": [0.0, -1.0, 0.2],
                                                                               "point": [0.0, 0.7, 0.0]})])])
    return [tub, tower]


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_compiled_csg_agrees_with_the_eager_trees_to_rounding(dtype):
    """sim/native.cpp's CSG program gives each tree's, each pose's and the walls' distance as the eager torch
    path does (to rounding), for every primitive and operator, 2D and 3D, static and moving solids."""
    from sim import native
    from sim.motion import Motion

    if native.module() is None:
        pytest.skip("no compiled kernels on this machine")
    torch.manual_seed(5)
    tol = 1e-12 if dtype == torch.float64 else 2e-6
    cases = [(2, _trees(), [None, Motion("rotate", {"center": [0.5, 0.4], "omega": -2.0}), None,
                         Motion("oscillate", {"direction": [0.6, 0.8], "amplitude": 0.1, "period": 0.7})]),
             (3, _trees3(), [Motion("rotate", {"center": [0.5, 0.5, 0.5], "axis": [0.0, 0.6, 0.8], "omega": 1.5}),
                          Motion("translate", {"velocity": [0.1, -0.2, 0.3]})])]
    for d, trees, motions in cases:
        x = torch.rand(3000, d, dtype=dtype) * 1.2 - 0.1
        for moving in (None, motions):
            solids = Solids(trees, [1.0] * d, motions=moving, t=0.3)
            with native.disabled():
                want = [solids.sdf(x), solids.obstacles_sdf(x)] + [solids._shape_sdf(i, x) for i in range(len(trees))]
            got = [solids.sdf(x), solids.obstacles_sdf(x)] + [solids._shape_sdf(i, x) for i in range(len(trees))]
            for g, w in zip(got, want):
                assert g.dtype == dtype and (g - w).abs().max() <= tol
            for tree in trees:
                with native.disabled():
                    w = tree.sdf(x)
                assert (tree.sdf(x) - w).abs().max() <= tol


def test_compiled_csg_folds_given_fields_as_the_whole_program_bit_for_bit_and_refuses_bad_programs():
    """The union of per-obstacle fields (sim/solids.py's cell fields) is the whole program's value bit for bit;
    a program that would read past its stack is refused with an error, not run."""
    from sim import native
    from sim.solids import BOX, UNION, Program

    if native.module() is None:
        pytest.skip("no compiled kernels on this machine")
    torch.manual_seed(6)
    solids = Solids(_trees3(), [1.0, 1.0, 1.0])
    x = torch.rand(4000, 3, dtype=torch.float32)
    fields = [solids._shape_sdf(i, x) for i in range(len(solids.shapes))]
    assert torch.equal(solids._union(x, fields), solids.obstacles_sdf(x))
    assert torch.equal(solids._union(x, [solids.obstacles_sdf(x)], walls=True), solids.sdf(x))
    bad = Program().op(BOX, [0.5] * 6).combine(UNION, 2, 0.6)
    with pytest.raises(RuntimeError, match="stack"):
        bad(x)
    with pytest.raises(RuntimeError, match="past the parameters"):
        Program().op(BOX, [0.5] * 4)(x)                         # a 2D box's parameters for 3D points
    assert solids._union(x[:0], [f[:0] for f in fields]).shape == (0,)


def test_compiled_csg_takes_wide_trees_and_many_obstacles_and_keeps_nan():
    """A union of 100 boxes and 70 obstacles (each combined as it comes, so the stack holds the tree's
    height) agree with the eager trees; a point that is not finite reads NaN on both paths."""
    from sim import native

    if native.module() is None:
        pytest.skip("no compiled kernels on this machine")
    torch.manual_seed(7)
    boxes = [Shape("box", {"min": [0.01 * k, 0.1, 0.2], "max": [0.01 * k + 0.05, 0.3, 0.4]}) for k in range(100)]
    wide = Solids([Shape("union", {}, boxes)] + boxes[:69], [1.0, 1.0, 1.0])
    x = torch.rand(500, 3, dtype=torch.float64)
    x[0, 1] = math.nan
    with native.disabled():
        want = wide.sdf(x)
    got = wide.sdf(x)
    assert torch.isnan(got[0]) and torch.isnan(want[0])
    # relative: the R-union of a hundred overlapping boxes reaches -4e7 m deep inside (each fold scales
    # a negative pair by up to 1.81, Shape.lipschitz)
    assert ((got[1:] - want[1:]).abs() <= 1e-12 * want[1:].abs().clamp_min(1)).all()
