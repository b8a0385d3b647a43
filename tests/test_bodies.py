import numpy as np
import pytest

import pendax as px


def test_rectangle_polygon_formulas():
    w, h = 0.3, 0.7
    area, c, i_c = px.polygon_area_centroid_inertia(
        [[1, 2], [1 + w, 2], [1 + w, 2 + h], [1, 2 + h]]
    )
    assert area == pytest.approx(w * h, rel=1e-14)
    np.testing.assert_allclose(c, [1 + w / 2, 2 + h / 2], rtol=1e-14)
    assert i_c == pytest.approx(w * h * (w**2 + h**2) / 12, rel=1e-12)


def test_triangle_polygon_formulas_clockwise():
    a, b = 0.6, 0.25
    # clockwise vertex order must give the same (positive) answers
    area, c, i_c = px.polygon_area_centroid_inertia([[0, 0], [0, b], [a, 0]])
    assert area == pytest.approx(a * b / 2, rel=1e-14)
    np.testing.assert_allclose(c, [a / 3, b / 3], rtol=1e-14)
    assert i_c == pytest.approx(a * b * (a**2 + b**2) / 36, rel=1e-12)


def test_polygon_body_rod_like_rectangle():
    # A thin rectangle hinged at the ends of its centre line: CM on the hinge line, psi = 0, b = 1/2.
    L, w = 1.0, 0.02
    body = px.polygon_body(
        [[0, -w / 2], [L, -w / 2], [L, w / 2], [0, w / 2]], [0, 0], [L, 0], 0.1, 1000
    )
    assert body.l == pytest.approx(L)
    assert body.b == pytest.approx(0.5)
    assert body.psi == pytest.approx(0.0, abs=1e-15)
    assert body.m == pytest.approx(0.1 * 1000 * L * w)
    assert body.J == pytest.approx(body.m * (L**2 + w**2) / 12)
    # hinge frame: upper hinge at the origin, lower hinge at (0, -l)
    np.testing.assert_allclose(body.outline[1], [-w / 2, -L], atol=1e-15)


def test_l_body_paper_numbers():
    b = px.l_body()
    assert b.area == pytest.approx(0.08, rel=1e-12)
    assert b.m == pytest.approx(6.28, rel=1e-12)
    assert b.J == pytest.approx(0.002833 * 0.01 * 7850, rel=2e-4)
    assert b.J == pytest.approx(0.01 * 7850 * (0.0028333333333), rel=1e-9)
    assert b.l == pytest.approx(np.hypot(0.35, 0.45), rel=1e-12)
    assert np.degrees(b.psi) == pytest.approx(27.681, abs=1e-3)
    assert b.b * b.l == pytest.approx(0.302076, abs=1e-6)
    # the hinge line makes 52.125 deg with the a-arm (from its end hinge back to the corner)
    edge = b.outline[0] - b.outline[1]
    hinge_dir = np.array([0.0, -1.0])
    ang = np.degrees(np.arccos(edge @ hinge_dir / np.linalg.norm(edge)))
    assert ang == pytest.approx(52.125, abs=1e-3)
    # caption's 24.444 deg: angle at the a-arm hinge between the arm and the line to the CM
    assert np.degrees(np.arctan2(0.125, 0.275)) == pytest.approx(24.444, abs=1e-3)
    assert ang - np.degrees(b.psi) == pytest.approx(24.444, abs=1e-3)


def test_l_body_other_hinge_and_mirror():
    bb = px.l_body(upper_hinge="b")
    assert abs(np.degrees(bb.psi)) == pytest.approx(24.88, abs=1e-2)
    assert bb.b * bb.l == pytest.approx(0.3335, abs=1e-4)
    assert bb.l == pytest.approx(0.570088, abs=1e-6)
    for hinge in "ab":
        a, m = px.l_body(upper_hinge=hinge), px.l_body(upper_hinge=hinge, mirror=True)
        assert m.psi == pytest.approx(-a.psi, abs=1e-14)
        assert (m.m, m.J, m.l, m.b) == pytest.approx((a.m, a.J, a.l, a.b), rel=1e-14)


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(a=-0.4), "a"),
        (dict(t=0.6), "t"),
        (dict(thickness=0.0), "thickness"),
        (dict(density=-1.0), "density"),
        (dict(upper_hinge="c"), "upper_hinge"),
    ],
)
def test_l_body_bad_input(kwargs, name):
    with pytest.raises(ValueError, match=name):
        px.l_body(**kwargs)


def test_polygon_bad_input():
    sq = [[0, 0], [1, 0], [1, 1], [0, 1]]
    with pytest.raises(ValueError, match="not simple"):
        px.polygon_body([[0, 0], [1, 1], [1, 0], [0, 1]], [0, 0], [1, 0], 1, 1)
    with pytest.raises(ValueError, match="lower_hinge"):
        px.polygon_body(sq, [0, 0], [0, 0], 1, 1)
    with pytest.raises(ValueError, match="centre of mass"):
        px.polygon_body(sq, [0.5, 0.5], [0, 0], 1, 1)
    with pytest.raises(ValueError, match="folds back"):  # collinear: zero area
        px.polygon_body([[0, 0], [1, 0], [2, 0]], [0, 0], [1, 0], 1, 1)
    with pytest.raises(ValueError, match="vertices"):
        px.polygon_body([[0, 0], [1, 0]], [0, 0], [1, 0], 1, 1)
