"""Figures in the layout of the paper (Figs. 3–22), the singular-manifold figure, animations:
`import pendax.plots`.

The only module that imports matplotlib. Every function returns the `Figure` (and saves it
when given `path`), for any number of bodies n: line plots show `default_bodies(n)` (the first,
middle and last body) unless told `bodies` (numbers 1 … n), and the angle, torque and error
histories of more than `MAX_LINES` = 10 bodies are colour maps over body index and t.
"""

from __future__ import annotations

import matplotlib

if matplotlib.get_backend().lower() not in ("agg", "module://matplotlib_inline.backend_inline"):
    matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.animation import FuncAnimation, PillowWriter  # noqa: E402
from matplotlib.collections import PolyCollection  # noqa: E402
from matplotlib.patches import Polygon  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

from ._dynamics import hinge_positions  # noqa: E402
from ._pendulum import Pendulum  # noqa: E402

__all__ = [
    "plot_angles",
    "plot_errors",
    "plot_lyapunov",
    "plot_torques",
    "plot_configuration",
    "plot_singular_manifold",
    "plot_tracking",
    "animate",
    "plot_sweep",
    "plot_envelopes",
    "plot_before_after",
    "default_bodies",
]

GROUPS = ((1, 3, 5), (7, 9, 10))
MAX_LINES = 10  # above this many bodies the default time histories are colour maps (body vs t)
MAX_HINGE_MARKS = 100  # longer chains: no dot per hinge (the bodies are a few pixels wide)


def _save(fig, path):
    if path is not None:
        fig.savefig(path, dpi=110, bbox_inches="tight")
        plt.close(fig)
    return fig


def default_bodies(n: int) -> list[int]:
    """The bodies a line plot shows by default: the first, the middle and the last, each once
    (1, 5, 10 for the paper's ten; 1, 2, 4 for four; 1 for one)."""
    return sorted({1, (n + 1) // 2, n})


def _check_bodies(bodies, n: int, name: str = "bodies") -> list[int]:
    """`bodies` as distinct body numbers (1 = the body at the pivot, ..., n = the tip body), in
    the order given; a ValueError naming `name` for an empty list, a 0 or a number above n."""
    try:
        items = list(bodies)
    except TypeError:
        raise ValueError(f"{name}: expected body numbers 1 … {n}, got {bodies!r}.") from None
    bad = [
        i for i in items
        if isinstance(i, bool) or not isinstance(i, int | np.integer) or not 1 <= i <= n
    ]  # fmt: skip
    if bad or not items:
        got = f"got {bad}" if bad else "got none"
        raise ValueError(f"{name}: body numbers run from 1 (at the pivot) to n = {n}, {got}.")
    return list(dict.fromkeys(int(i) for i in items))


def _histories(t, y, name, scale=1.0):
    """`t` `(T,)` and `y` `(T, n)` (a `(T,)` y is one body) as NumPy arrays."""
    t, y = np.asarray(t), np.asarray(y) * scale
    y = y[:, None] if y.ndim == 1 else y
    if t.ndim != 1 or y.ndim != 2 or y.shape[0] != t.shape[0]:
        raise ValueError(f"{name}: expected shape (T, n) for t of shape {t.shape}, got {y.shape}.")
    return t, y


def _panels(n, groups):
    """The bodies of each panel: the paper's groups for n = 10, one panel for n = 1, else the
    bodies in two halves; given `groups`, those (checked)."""
    if groups is GROUPS:
        if n == 10:
            return GROUPS
        h = (n + 1) // 2
        return (tuple(range(1, h + 1)),) + ((tuple(range(h + 1, n + 1)),) if n > 1 else ())
    try:
        panels = [tuple(_check_bodies(g, n, "groups")) for g in groups]
    except TypeError:
        raise ValueError(
            f"groups: expected tuples of body numbers 1 … {n}, got {groups!r}."
        ) from None
    if not panels:
        raise ValueError("groups: no panel given.")
    return panels


def _legend(ax, k):
    ax.legend(fontsize=8, ncols=1 + (k - 1) // MAX_LINES)


def _body_map(ax, t, y, label, cmap, symmetric):
    """`y` (time x body) as a colour map over t (s) and the body index, with a colour bar."""
    n = y.shape[1]
    lim = float(np.max(np.abs(y))) if y.size else 1.0
    kw = dict(vmin=-lim, vmax=lim) if symmetric and lim > 0 else {}
    mesh = ax.pcolormesh(t, np.arange(1, n + 1), y.T, shading="nearest", cmap=cmap,
                         rasterized=True, **kw)  # fmt: skip
    ax.figure.colorbar(mesh, ax=ax, label=label)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("body index")
    ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    return mesh


def _two_panels(t, y, name, groups, ylabel, sym, title, path=None, scale=1.0, cmap="viridis",
                symmetric=False):  # fmt: skip
    t, y = _histories(t, y, name, scale)
    if groups is GROUPS and y.shape[1] > MAX_LINES:
        fig, ax = plt.subplots(figsize=(8, 4))
        _body_map(ax, t, y, f"${sym}$: {ylabel}", cmap, symmetric)
        ax.set_title(title)
        return _save(fig, path)
    panels = _panels(y.shape[1], groups)
    fig, axes = plt.subplots(1, len(panels), figsize=(0.5 + 5.25 * len(panels), 3.8),
                             sharex=True, squeeze=False)  # fmt: skip
    for k, (ax, grp) in enumerate(zip(axes[0], panels, strict=True)):
        for i in grp:
            ax.plot(t, y[:, i - 1], label=f"${{{sym}}}_{{{i}}}$")
        ax.set_xlabel("t (s)")
        ax.set_ylabel(ylabel)
        if len(panels) > 1:
            ax.set_title(f"({chr(97 + k) if k < 26 else k + 1})")
        ax.grid(alpha=0.3)
        _legend(ax, len(grp))
    fig.suptitle(title)
    return _save(fig, path)


def plot_angles(t, theta, title="Angles", path=None, sym=r"\theta", groups=GROUPS):
    """Angles in degrees of bodies 1, 3, 5 and 7, 9, 10 (Figs. 4, 7, 10, 13, 16, 20); other
    n <= 10: the bodies in two halves (one panel for n = 1); n > 10: a colour map over body
    index and t. `groups` given (tuples of body numbers 1 … n): one panel of lines each, any n."""
    return _two_panels(
        t, theta, "theta", groups, "angle (deg)", sym, title, path, scale=180 / np.pi
    )


def plot_torques(t, Q, title="Control torques", path=None, sym="Q^C", groups=GROUPS):
    """Torques (N m) at hinges 1, 3, 5 and 7, 9, 10 (Figs. 6, 9, 12, 15, 18, 22); other
    n <= 10: the bodies in two halves (one panel for n = 1); n > 10: a colour map over body
    index and t. `groups` given (tuples of body numbers 1 … n): one panel of lines each, any n."""
    return _two_panels(t, Q, "Q", groups, "torque (N m)", sym, title, path, cmap="RdBu_r",
                       symmetric=True)  # fmt: skip


def plot_errors(t, theta, theta_final, bodies=None, title="Errors", path=None):
    """Errors $e_i = \\theta_i - \\theta_i^{final}$ in degrees with an inset from 20 s on (the
    paper's 20–25 s; Figs. 5a, 8a, 11a) of `default_bodies(n)`, or, n > 10, a colour map over
    body index and t. `bodies` given (numbers 1 … n, else a ValueError): their lines, any n."""
    t, e = _histories(t, np.degrees(np.asarray(theta) - np.asarray(theta_final)), "theta")
    if bodies is None and e.shape[1] > MAX_LINES:
        fig, ax = plt.subplots(figsize=(8, 4))
        _body_map(ax, t, e, "$e$: error (deg)", "RdBu_r", True)
        ax.set_title(title)
        return _save(fig, path)
    bodies = default_bodies(e.shape[1]) if bodies is None else _check_bodies(bodies, e.shape[1])
    fig, ax = plt.subplots(figsize=(6.5, 4))
    for i in bodies:
        ax.plot(t, e[:, i - 1], label=f"$e_{{{i}}}$")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("error (deg)")
    ax.grid(alpha=0.3)
    _legend(ax, len(bodies))
    m = t >= 20.0
    if m.sum() > 2 and t[0] < 20.0:
        ins = ax.inset_axes([0.5, 0.45, 0.45, 0.4])
        for i in bodies:
            ins.plot(t[m], e[m, i - 1])
        ins.set_title(f"20–{t[-1]:.3g} s", fontsize=8)
        ins.set_xlabel("t (s)", fontsize=7)
        ins.set_ylabel("error (deg)", fontsize=7)
        ins.tick_params(labelsize=7)
    ax.set_title(title)
    return _save(fig, path)


def plot_lyapunov(
    t, V, alpha=1.0, V_other=None, label_other="nominal", title="Lyapunov function", path=None
):
    """$V(t)$ on a log axis beside $V_0e^{-\\alpha t}$ (Figs. 5b, 8b, 11b, 19)."""
    t, V = np.asarray(t), np.asarray(V)
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
    axes[0].semilogy(t, V, label="V(t)")
    axes[0].semilogy(t, V[0] * np.exp(-alpha * t), "--", label=r"$V_0e^{-\alpha t}$")
    if V_other is not None:
        axes[0].semilogy(t, np.asarray(V_other), ":", label=label_other)
    axes[0].set_xlabel("t (s)")
    axes[0].set_ylabel("V")
    axes[0].legend(fontsize=8)
    axes[0].grid(alpha=0.3, which="both")
    rel = np.abs(V / (V[0] * np.exp(-alpha * t)) - 1.0)
    axes[1].semilogy(t, np.maximum(rel, 1e-17))
    axes[1].set_xlabel("t (s)")
    axes[1].set_ylabel(r"$|V/(V_0e^{-\alpha t}) - 1|$")
    axes[1].set_title("relative deviation from the exponential")
    axes[1].grid(alpha=0.3, which="both")
    fig.suptitle(title)
    return _save(fig, path)


def _body_polygons(p: Pendulum, theta: np.ndarray, hinges: np.ndarray) -> np.ndarray:
    """The outlines `(n, k, 2)` turned by `theta` `(n,)` about their upper hinges."""
    o = np.asarray(p.outline)
    c, s = np.cos(theta)[:, None], np.sin(theta)[:, None]
    turned = np.stack([c * o[..., 0] - s * o[..., 1], s * o[..., 0] + c * o[..., 1]], axis=-1)
    return turned + hinges[:-1, None, :]


def _draw(ax, p, theta, patches=True):
    """The chain at `theta`: L-bodies (a `Polygon` patch each, or one `PolyCollection`), the
    dashed hinge line, a dot per hinge (n <= MAX_HINGE_MARKS), pivot and tip. Returns
    `move(theta, hinges)`, which puts the same artists at another state (the GIF's frames)."""
    theta = np.asarray(theta, dtype=np.float64)
    hinges = np.asarray(hinge_positions(p, theta))
    big = p.n > MAX_HINGE_MARKS
    style = dict(fc="#9ab", ec="#345", lw=0.3 if big else 0.8, alpha=0.85)
    bodies = None
    if p.outline is not None:
        polys = _body_polygons(p, theta, hinges)
        if patches:
            # add_artist: add_patch's data-limit update costs ~1 ms a body (limits are fixed)
            bodies = [ax.add_artist(Polygon(q, closed=True, **style)) for q in polys]
        else:
            bodies = ax.add_collection(PolyCollection(polys, **style), autolim=False)
    (line,) = ax.plot(hinges[:, 0], hinges[:, 1], "--", color="0.3", lw=0.8)
    marks = None
    if 1 < p.n <= MAX_HINGE_MARKS:
        (marks,) = ax.plot(hinges[1:-1, 0], hinges[1:-1, 1], "o", color="C3",
                           ms=3 if p.n <= 30 else 1.5)  # fmt: skip
    ax.plot([0], [0], "o", color="k", ms=7)
    (tip,) = ax.plot(hinges[-1:, 0], hinges[-1:, 1], "D", color="C2", ms=6)

    def move(theta, hinges):
        if p.outline is not None:
            polys = _body_polygons(p, theta, hinges)
            if patches:
                for q, xy in zip(bodies, polys, strict=True):
                    q.set_xy(xy)
            else:
                bodies.set_verts(polys)
        line.set_data(hinges[:, 0], hinges[:, 1])
        if marks is not None:
            marks.set_data(hinges[1:-1, 0], hinges[1:-1, 1])
        tip.set_data(hinges[-1:, 0], hinges[-1:, 1])

    return move


def _frame_limits(ax, p):
    """Square limits of the reach of the whole chain, sum of l_i (every body inside)."""
    r = float(np.sum(np.asarray(p.l))) + 0.6
    ax.set_xlim(-r, r)
    ax.set_ylim(-r, r)
    ax.set_aspect("equal")
    ax.grid(alpha=0.2)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")


def plot_configuration(p: Pendulum, theta, title="Configuration", path=None):
    """The pendulum drawn at `theta` (Fig. 3): L-bodies (one patch each), pivot (dot), hinges
    (dots up to n = 100), dashed hinge line and the tip of the last body (diamond)."""
    fig, ax = plt.subplots(figsize=(5, 5))
    _draw(ax, p, np.asarray(theta))
    _frame_limits(ax, p)
    ax.set_title(title)
    return _save(fig, path)


def plot_singular_manifold(
    t, norm_A, V, lam, Q_c, a2=1.0, t_steps=None, norm_A_steps=None, V_steps=None,
    window=(0.5, 0.8), title="The singular manifold A = 0", path=None, bodies=None,
):  # fmt: skip
    """$|A|$, the normalised distance $|A|^2/(2a_2V)$ (floor 0), $\\lambda$ and $Q^C$ of the
    `bodies` (default `default_bodies(n)`) where the controller grazes $A = 0$
    (docs/paper-notes.md, 'The singular manifold'), over the whole run and zoomed on `window`."""
    t, norm_A, V, lam = (np.asarray(x) for x in (t, norm_A, V, lam))
    t, Q_c = _histories(t, Q_c, "Q_c")
    bodies = default_bodies(Q_c.shape[1]) if bodies is None else _check_bodies(bodies, Q_c.shape[1])
    fig, axes = plt.subplots(2, 3, figsize=(14, 6.5))
    src = [(t, norm_A, V)]
    if t_steps is not None:
        src.append((np.asarray(t_steps), np.asarray(norm_A_steps), np.asarray(V_steps)))
    for row, (lo, hi) in enumerate([(t[0], t[-1]), window]):
        ax = axes[row, 0]
        for k, (tt, a, v) in enumerate(src):
            m = (tt >= lo) & (tt <= hi)
            style = "-" if k == 0 else ".-"
            lab = "saved" if k == 0 else "solver steps"
            ax.semilogy(tt[m], np.maximum(a[m], 1e-300), style, ms=2, label=f"|A| ({lab})")
            ax.semilogy(tt[m], np.maximum(a[m] ** 2 / (2 * a2 * v[m]), 1e-300), style, ms=2,
                        label=f"|A|²/(2a₂V) ({lab})")  # fmt: skip
        ax.set_xlabel("t (s)")
        ax.set_ylabel("|A|, |A|²/(2a₂V)")
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3, which="both")
        m = (t >= lo) & (t <= hi)
        axes[row, 1].semilogy(t[m], np.abs(lam[m]))
        axes[row, 1].set_ylabel(r"$|\lambda|$")
        axes[row, 1].set_xlabel("t (s)")
        axes[row, 1].grid(alpha=0.3, which="both")
        for i in bodies:
            axes[row, 2].plot(t[m], Q_c[m, i - 1], label=f"$Q^C_{{{i}}}$")
        axes[row, 2].set_ylabel("torque (N m)")
        axes[row, 2].set_xlabel("t (s)")
        axes[row, 2].legend(fontsize=7, ncols=1 + (len(bodies) - 1) // MAX_LINES)
        axes[row, 2].grid(alpha=0.3)
    axes[0, 0].set_title("whole run")
    axes[1, 0].set_title(f"zoom {window[0]}–{window[1]} s")
    fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)


def plot_tracking(t, e, edot, bound_e, bound_edot, bodies=None, title="Tracking errors", path=None):
    """$e_{a,i}$ and $\\dot e_{a,i}$ of the `bodies` (numbers 1 … n, else a ValueError; default
    `default_bodies(n)`: 1, 5, 10 for the paper's ten) against the Eq. (45) bounds (Figs. 14,
    17, 21); where bodies are left out, also the maximum over all n bodies (grey)."""
    t, e = _histories(t, e, "e")
    t, edot = _histories(t, edot, "edot")
    n = e.shape[1]
    bodies = default_bodies(n) if bodies is None else _check_bodies(bodies, n)
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
    for ax, y, bnd, name in (
        (axes[0], e, bound_e, "e_{a,%s}"),
        (axes[1], edot, bound_edot, r"\dot e_{a,%s}"),
    ):
        for i in bodies:
            ax.plot(t, y[:, i - 1], label=f"${name % i}$")
        if len(bodies) < n:
            ax.plot(t, np.abs(y).max(axis=1), color="0.6", lw=0.8,
                    label=rf"$\max_i|{name % 'i'}|$ ({n} bodies)")  # fmt: skip
        ax.axhline(bnd, color="r", ls="--", lw=0.8, label="Eq. (45) bound")
        ax.axhline(-bnd, color="r", ls="--", lw=0.8)
        ax.set_yscale("symlog", linthresh=max(float(np.abs(y).max()), 1e-300) / 10)
        ax.set_xlabel("t (s)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, ncols=1 + len(bodies) // MAX_LINES)
    axes[0].set_title("(a) position error (rad)")
    axes[1].set_title("(b) velocity error (rad/s)")
    axes[0].set_ylabel(r"$e_a$ (rad)")
    axes[1].set_ylabel(r"$\dot e_a$ (rad/s)")
    fig.suptitle(title)
    return _save(fig, path)


def animate(p: Pendulum, t, theta, path, fps: int = 10, speed: float = 1.0, title: str = ""):
    """An animated GIF of the motion (drawn L-bodies, time stamp), `fps` frames per second of
    video at `speed` × real time. The artists of the first frame are moved, not redrawn."""
    t, theta = _histories(t, theta, "theta")
    n_frames = max(2, int((t[-1] - t[0]) / speed * fps) + 1)
    times = np.linspace(t[0], t[-1], n_frames)
    idx = np.clip(np.searchsorted(t, times), 0, len(t) - 1)
    states = theta[idx].astype(np.float64)
    hinges = np.asarray(hinge_positions(p, states))  # every frame's hinges in one call
    fig, ax = plt.subplots(figsize=(4.5, 4.5))
    _frame_limits(ax, p)
    stamp = ax.text(0.02, 0.95, "", transform=ax.transAxes)
    ax.set_title(title)
    move = _draw(ax, p, states[0], patches=False)
    fig.tight_layout()  # the y label inside the frame

    def update(k):
        move(states[k], hinges[k])
        stamp.set_text(f"t = {t[idx[k]]:5.2f} s")

    anim = FuncAnimation(fig, update, frames=n_frames, blit=False)
    anim.save(path, writer=PillowWriter(fps=fps))
    plt.close(fig)
    return path


def plot_sweep(result, title="Monte-Carlo sweep", path=None):
    """Histograms of max |e_a| and max |ė_a| against the Eq. (45) bounds, and the β that
    Eq. (53) required per sample against the β used, over the successful samples of `result`:
    a `SweepResult` or the `SweepStats` of a streamed sweep (its `histogram`s)."""
    fig, axes = plt.subplots(1, 3, figsize=(14, 3.8))
    for ax, key, ref, margin, lab, ref_lab in (
        (axes[0], "max_abs_e", result.bound_e, 3, r"max $|e_{a,i}|$ (rad)", "Eq. (45) bound"),
        (axes[1], "max_abs_edot", result.bound_edot, 3, r"max $|\dot e_{a,i}|$ (rad/s)",
         "Eq. (45) bound"),
        (axes[2], "beta_required", result.beta, 2, "β required by Eq. (53)",
         f"β used = {result.beta:g}"),
    ):  # fmt: skip
        h = result.histogram(key)
        lo, hi = max(min(h.min, ref), 1e-300) / margin, max(h.max, ref) * margin
        edges, counts = h.coarse(lo, hi)
        ax.stairs(counts, edges, fill=True)
        ax.axvline(ref, color="r", ls="--", label=ref_lab)
        ax.set_xscale("log")
        ax.set_xlabel(lab)
        ax.set_ylabel("samples")
        ax.yaxis.set_major_locator(MaxNLocator(integer=True))
        ax.legend(fontsize=8)
    fig.suptitle(f"{title}: {result.succeeded}/{result.samples} succeeded, "
                 f"{result.within_bounds_fraction:.1%} within bounds")  # fmt: skip
    fig.tight_layout()
    return _save(fig, path)


def plot_envelopes(result, title="Monte-Carlo sweep over time", path=None):
    """The sweep's envelopes over time, on a log scale: at each time of its grid, the median
    and the 90, 99 and 100 % bands over the successful samples of max over the bodies of
    $|e_{a,i}|$ and $|\\dot e_{a,i}|$ (with the Eq. 45 bounds) and of the β that Eq. (53)
    requires (with the β used). `result`: a `SweepResult` (exact quantiles) or the `SweepStats`
    of a streamed sweep (log-binned, within 12 %), both from their `envelope`; drawn without
    any per-sample array."""
    fig, axes = plt.subplots(1, 3, figsize=(14, 3.8), sharex=True)
    for ax, key, ref, lab, ref_lab in (
        (axes[0], "abs_e", result.bound_e, r"max$_i$ $|e_{a,i}|$ (rad)", "Eq. (45) bound"),
        (axes[1], "abs_edot", result.bound_edot, r"max$_i$ $|\dot e_{a,i}|$ (rad/s)",
         "Eq. (45) bound"),
        (axes[2], "beta_required", result.beta, "β required by Eq. (53)",
         f"β used = {result.beta:g}"),
    ):  # fmt: skip
        ax.axhline(ref, color="r", ls="--", label=ref_lab)
        ax.set_yscale("log")
        ax.set_xlabel("t (s)")
        ax.set_ylabel(lab)
        if not result.succeeded:  # nothing to band: the bounds alone, and why
            ax.text(0.5, 0.5, "no successful sample", transform=ax.transAxes, ha="center")
            ax.legend(fontsize=7)
            continue
        t, med = result.envelope(key, 0.5)
        bands = [result.envelope(key, q)[1] for q in (0.9, 0.99, 1.0)]
        # an exact 0 (the error at t = 0) has no place on a log axis: a gap there
        pos = lambda y: np.where(y > 0, y, np.nan)
        lower = med
        for upper, alpha, lab_q in zip(bands, (0.45, 0.3, 0.15), ("90 %", "99 %", "100 %"),
                                       strict=True):  # fmt: skip
            ax.fill_between(t, pos(lower), pos(upper), color="C0", alpha=alpha, lw=0,
                            label=f"≤ {lab_q}")  # fmt: skip
            lower = upper
        ax.plot(t, pos(med), color="C0", lw=1.2, label="median")
        ax.legend(fontsize=7)
    fig.suptitle(f"{title}: {result.succeeded} successful samples of {result.samples}")
    fig.tight_layout()
    return _save(fig, path)


def plot_before_after(rb, ra, res, uncertain, path=None, theta_f=0.0):
    """V, torques and errors of two runs (`rb` with the initial gains, `ra` with the tuned ones
    of the `TuningResult` `res`): `pendax tune`'s `before_after.png`. The torques of every body
    (n <= 10), else their maximum over the bodies, $\\max_i|Q^C_i|$."""
    fig, ax = plt.subplots(3, 1, figsize=(7, 8), sharex=True)
    many = False
    for r, lab, c in ((rb, "paper gains", "C0"), (ra, "tuned gains", "C3")):
        t, q = _histories(r.t, r.Q_c, "Q_c")
        ax[0].semilogy(t, np.asarray(r.V), c, label=lab)
        many = many or q.shape[1] > MAX_LINES
        if q.shape[1] > MAX_LINES:
            ax[1].plot(t, np.abs(q).max(axis=1), c, lw=0.9)
        else:
            ax[1].plot(t, q, c, lw=0.7, alpha=0.8)
        ax[1].plot([], [], c, label=lab)
        if uncertain:  # e_a = 0 at t = 0 (both systems start at theta0): a gap, not 1e-300
            err = np.max(np.abs(_histories(t, r.e, "e")[1]), axis=1)
        else:
            err = np.linalg.norm(_histories(t, r.theta, "theta")[1] - theta_f, axis=1)
        ax[2].semilogy(t, np.where(err > 0, err, np.nan), c, label=lab)
    ax[0].set_ylabel("V")
    ax[1].set_ylabel(r"$\max_i|Q^C_i|$ (N m)" if many else "$Q^C$ (N m)")
    ax[2].set_ylabel(r"$\max_i|e_{a,i}|$ (rad)" if uncertain else r"$\|\theta-\theta_f\|$ (rad)")
    ax[2].set_xlabel("t (s)")
    g0, g1 = res.initial_gains, res.gains
    ax[0].set_title(
        "before: " + ", ".join(f"{k}={g0[k]:.3g}" for k in res.names)
        + "\nafter: " + ", ".join(f"{k}={g1[k]:.3g}" for k in res.names),
        fontsize=9,
    )  # fmt: skip
    for a in ax:
        a.legend(fontsize=8)
        a.grid(alpha=0.3)
    fig.tight_layout()
    return _save(fig, path)
