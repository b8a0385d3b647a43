"""Rigid planar bodies (Fig. 1, Fig. 2): from geometry to the parameters (m, J, l, b, ψ).

A body of the pendulum is fully described, for Eqs. (4)–(8), by its mass $m$, its moment of
inertia $J$ about its centre of mass (CM), the distance $l$ between its upper and lower hinges,
the ratio $b$ (the CM lies at distance $bl$ from the upper hinge) and the angle $\\psi$ from the
hinge line (upper → lower hinge) to the line upper hinge → CM, counter-clockwise positive.
Here these are always *computed* from a polygon and two hinge points, never typed in.
"""

from __future__ import annotations

import numpy as np
from jaxtyping import ArrayLike

__all__ = ["Body", "polygon_body", "l_body", "polygon_area_centroid_inertia"]


class Body:
    """A planar rigid body reduced to the parameters of Fig. 1.

    **Attributes:**

    - `m`: mass (kg); `J`: moment of inertia about the CM, normal to the plane (kg m²);
    - `l`: hinge distance (m); `b`: CM distance from the upper hinge over `l`;
    - `psi`: angle (rad) from the hinge line to the upper-hinge → CM line, counter-clockwise;
    - `outline`: the polygon in the *hinge frame* (upper hinge at the origin, lower hinge at
      $(0, -l)$, i.e. the body as it hangs at $\\theta = 0$), shape `(k, 2)`, for drawing;
    - `area`, `second_moment`: area (m²) and polar second moment of area about the CM (m⁴), so
      that `m = thickness * density * area` and `J = thickness * density * second_moment`.

    Bodies are plain NumPy values (fixed geometry); `Pendulum` turns them into JAX arrays.
    """

    __slots__ = ("m", "J", "l", "b", "psi", "outline", "area", "second_moment")

    def __init__(self, m, J, l, b, psi, outline, area, second_moment):
        self.m = float(m)
        self.J = float(J)
        self.l = float(l)
        self.b = float(b)
        self.psi = float(psi)
        self.outline = np.asarray(outline, dtype=np.float64)
        self.area = float(area)
        self.second_moment = float(second_moment)

    def __repr__(self) -> str:
        return (
            f"Body(m={self.m:.6g}, J={self.J:.6g}, l={self.l:.6g}, b={self.b:.6g}, "
            f"psi={np.degrees(self.psi):.6g} deg)"
        )


def _orient(a, b, c) -> float:
    return float(np.sign((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])))


def _on_segment(a, b, c) -> bool:
    """c, collinear with a–b, lies on the closed segment a–b."""
    return bool(min(a[0], b[0]) <= c[0] <= max(a[0], b[0]) and
                min(a[1], b[1]) <= c[1] <= max(a[1], b[1]))  # fmt: skip


def _segments_touch(p1, p2, q1, q2) -> bool:
    """The closed segments p1–p2 and q1–q2 share a point (crossing, touching or overlapping)."""
    o1, o2 = _orient(p1, p2, q1), _orient(p1, p2, q2)
    o3, o4 = _orient(q1, q2, p1), _orient(q1, q2, p2)
    if o1 * o2 < 0 and o3 * o4 < 0:
        return True
    return bool(
        (o1 == 0 and _on_segment(p1, p2, q1)) or (o2 == 0 and _on_segment(p1, p2, q2))
        or (o3 == 0 and _on_segment(q1, q2, p1)) or (o4 == 0 and _on_segment(q1, q2, p2))
    )  # fmt: skip


def _check_simple(v: np.ndarray) -> None:
    """A simple polygon: no zero-length edge, no edge folding back onto the previous one, and
    no two non-adjacent edges that cross, touch or overlap."""
    k = len(v)
    edges = [(v[i], v[(i + 1) % k]) for i in range(k)]
    for i, (a, b) in enumerate(edges):
        if np.allclose(a, b, rtol=0, atol=0):
            raise ValueError(f"vertices: vertex {i} repeats (edge {i} has zero length).")
        c = edges[(i + 1) % k][1]
        d1, d2 = b - a, c - b
        if d1[0] * d2[1] - d1[1] * d2[0] == 0 and d1 @ d2 < 0:
            raise ValueError(f"vertices: the outline folds back on itself at vertex {(i + 1) % k}.")
    for i in range(k):
        for j in range(i + 1, k):
            if j == i + 1 or (i == 0 and j == k - 1):
                continue  # adjacent edges share a vertex
            if _segments_touch(*edges[i], *edges[j]):
                raise ValueError(
                    f"vertices: the polygon is not simple (edge {i} crosses or touches edge {j})."
                )


def _distance_to_polygon(v: np.ndarray, q: np.ndarray) -> float:
    """Distance from the point q to the closed polygon v (0 inside or on it)."""
    k = len(v)
    inside = False
    for i in range(k):
        a, b = v[i], v[(i + 1) % k]
        if (a[1] > q[1]) != (b[1] > q[1]) and q[0] < a[0] + (q[1] - a[1]) * (b[0] - a[0]) / (
            b[1] - a[1]
        ):
            inside = not inside
    if inside:
        return 0.0
    dists = []
    for i in range(k):
        a, b = v[i], v[(i + 1) % k]
        t = np.clip((q - a) @ (b - a) / ((b - a) @ (b - a)), 0.0, 1.0)
        dists.append(float(np.hypot(*(q - a - t * (b - a)))))
    return min(dists)


HINGE_REACH = 0.25
"""How far outside its body a hinge may lie, as a fraction of the body's diameter."""


def polygon_area_centroid_inertia(vertices: ArrayLike) -> tuple[float, np.ndarray, float]:
    """Area, centroid and polar second moment of area about the centroid of a simple polygon.

    Shoelace formulas: with $w_i = x_i y_{i+1} - x_{i+1} y_i$,
    $A = \\tfrac12\\sum w_i$, $c = \\tfrac{1}{6A}\\sum w_i (p_i + p_{i+1})$ and
    $I_O = \\tfrac1{12}\\sum w_i (x_i^2 + x_i x_{i+1} + x_{i+1}^2 + y_i^2 + y_i y_{i+1} + y_{i+1}^2)$,
    moved to the centroid by the parallel-axis theorem. Either orientation is accepted.

    **Returns:** `(area, centroid, second_moment)` with `area > 0`.
    """
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 2 or v.shape[0] < 3:
        raise ValueError(f"vertices: expected shape (k >= 3, 2), got {v.shape}.")
    if not np.all(np.isfinite(v)):
        raise ValueError("vertices: must be finite.")
    _check_simple(v)
    x, y = v[:, 0], v[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    w = x * yn - xn * y
    area = 0.5 * w.sum()
    if abs(area) < 1e-300:
        raise ValueError("vertices: the polygon has zero area.")
    cx = ((x + xn) * w).sum() / (6.0 * area)
    cy = ((y + yn) * w).sum() / (6.0 * area)
    i_o = (w * (x**2 + x * xn + xn**2 + y**2 + y * yn + yn**2)).sum() / 12.0
    area_abs = abs(area)
    i_c = abs(i_o) - area_abs * (cx**2 + cy**2)
    return area_abs, np.array([cx, cy]), i_c


def polygon_body(
    vertices: ArrayLike,
    upper_hinge: ArrayLike,
    lower_hinge: ArrayLike,
    thickness: float,
    density: float,
) -> Body:
    """A body cut from a plate of uniform `thickness` and `density` in the shape of a polygon.

    `vertices` `(k, 2)` describe a simple polygon (any orientation) in any planar frame;
    `upper_hinge` and `lower_hinge` are two distinct points in that frame (for the last body
    the lower "hinge" is any reference point, e.g. the tip; Sect. 2). Returns the body with
    $m = t_h\\rho A$, $J = t_h\\rho I_C$, $l = |O_{i+1} - O_i|$, $bl = |C - O_i|$ and
    $\\psi = \\angle(O_{i+1} - O_i,\\ C - O_i)$, counter-clockwise positive (Fig. 1).
    """
    if not (np.isfinite(thickness) and thickness > 0):
        raise ValueError(f"thickness: must be positive and finite, got {thickness}.")
    if not (np.isfinite(density) and density > 0):
        raise ValueError(f"density: must be positive and finite, got {density}.")
    area, c, i_c = polygon_area_centroid_inertia(vertices)
    p_up = np.asarray(upper_hinge, dtype=np.float64).reshape(2)
    p_lo = np.asarray(lower_hinge, dtype=np.float64).reshape(2)
    if not (np.all(np.isfinite(p_up)) and np.all(np.isfinite(p_lo))):
        raise ValueError("upper_hinge, lower_hinge: must be finite.")
    v = np.asarray(vertices, dtype=np.float64)
    diameter = float(np.max(np.hypot(*(v[:, None, :] - v[None, :, :]).transpose(2, 0, 1))))
    for name, q in (("upper_hinge", p_up), ("lower_hinge", p_lo)):
        dist = _distance_to_polygon(v, q)
        if dist > HINGE_REACH * diameter:
            raise ValueError(
                f"{name}: lies {dist:.4g} m outside the body, more than {HINGE_REACH:g} of its "
                f"diameter ({diameter:.4g} m); hinges sit on or near the body (same frame as "
                "`vertices`?)."
            )
    u = p_lo - p_up
    l = float(np.hypot(*u))
    if l <= 0.0:
        raise ValueError("lower_hinge: must differ from upper_hinge (l = 0).")
    r = c - p_up
    bl = float(np.hypot(*r))
    if bl <= 0.0:
        raise ValueError(
            "upper_hinge: coincides with the centre of mass (b = 0); Eqs. (4)-(8) need b > 0."
        )
    psi = float(np.arctan2(u[0] * r[1] - u[1] * r[0], u @ r))
    # Hinge frame: upper hinge at the origin, hinge line along -y (the body at theta = 0).
    rot = -0.5 * np.pi - np.arctan2(u[1], u[0])
    cr, sr = np.cos(rot), np.sin(rot)
    rmat = np.array([[cr, -sr], [sr, cr]])
    outline = (np.asarray(vertices, dtype=np.float64) - p_up) @ rmat.T
    scale = thickness * density
    return Body(scale * area, scale * i_c, l, bl / l, psi, outline, area, i_c)


def l_body(
    a: float = 0.4,
    b: float = 0.5,
    t: float = 0.1,
    thickness: float = 0.01,
    density: float = 7850.0,
    upper_hinge: str = "a",
    mirror: bool = False,
) -> Body:
    """The L-shaped body of Fig. 2 (Sect. 3.2), as a `polygon_body`.

    Outer corner at the origin, the arm of outer length `a` along $+x$ and the arm of outer
    length `b` along $+y$, both of width `t`; the hinges sit at the mid-points of the two arm
    end faces, $(a, t/2)$ and $(t/2, b)$. `upper_hinge="a"` (default) puts the upper hinge on
    the end of the `a` arm: both angles of Fig. 2's caption (52.125° and 24.444°) are measured
    at that hinge, which gives $\\psi = +27.681°$, $bl = 0.302076$ m, $l = 0.570088$ m
    (docs/paper-notes.md, 'Fig. 2 geometry'). `upper_hinge="b"` uses the other end ($|\\psi| = 24.88°$, $bl = 0.3335$ m);
    `mirror=True` draws the mirror image (the sign of $\\psi$ flips).

    With the defaults: area 0.08 m², $m = 6.28$ kg, $J = 0.002833\\,t_h\\rho = 0.2224$ kg m².
    """
    for name, val in (("a", a), ("b", b), ("t", t)):
        if not (np.isfinite(val) and val > 0):
            raise ValueError(f"{name}: must be positive and finite, got {val}.")
    if not (t < a and t < b):
        raise ValueError(f"t: the arm width must be smaller than a and b, got t={t}.")
    if upper_hinge not in ("a", "b"):
        raise ValueError(f"upper_hinge: must be 'a' or 'b', got {upper_hinge!r}.")
    verts = np.array([[0.0, 0.0], [a, 0.0], [a, t], [t, t], [t, b], [0.0, b]])
    h_a, h_b = np.array([a, 0.5 * t]), np.array([0.5 * t, b])
    if mirror:
        flip = np.array([-1.0, 1.0])
        verts, h_a, h_b = verts[::-1] * flip, h_a * flip, h_b * flip
    up, lo = (h_a, h_b) if upper_hinge == "a" else (h_b, h_a)
    return polygon_body(verts, up, lo, thickness, density)
