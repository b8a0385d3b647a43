"""The figures a user opens: every axis labelled, counts on integer ticks."""

import re
import warnings
from types import SimpleNamespace

import numpy as np
import pytest
from matplotlib.collections import QuadMesh

import pendax as px
from pendax import plots


def _labelled(fig):
    for ax in fig.axes:
        assert ax.get_xlabel() and ax.get_ylabel(), ax.get_title()


def test_configuration_and_animation_frames_have_labelled_axes(tmp_path):
    p = px.paper_pendulum(3)
    fig = plots.plot_configuration(p, np.zeros(3))
    _labelled(fig)
    plots.plt.close(fig)
    # the GIF's frames are drawn on the same axes setup (_frame_limits): check one frame
    fig = plots.plt.figure()
    ax = fig.add_subplot()
    plots._frame_limits(ax, p)
    _labelled(fig)
    plots.plt.close(fig)
    plots.animate(p, np.linspace(0, 0.2, 3), np.zeros((3, 3)), tmp_path / "a.gif", fps=5)
    assert (tmp_path / "a.gif").stat().st_size > 0


def test_sweep_histograms_count_on_integer_ticks():
    rng = np.random.default_rng(0)
    k = 7
    stats = {
        "success": np.ones(k, bool), "within_bounds": np.ones(k, bool),
        "max_abs_e": rng.uniform(1e-11, 1e-10, k), "max_abs_edot": rng.uniform(1e-10, 1e-9, k),
        "beta_required": rng.uniform(50, 100, k),
    }  # fmt: skip
    res = px.SweepResult(1e-5, 2e-4, 1e5, 1e-4, 1.0, 1, 1, params={}, stats=stats)
    fig = plots.plot_sweep(res)
    _labelled(fig)
    fig.canvas.draw()
    for ax in fig.axes:
        ticks = ax.get_yticks()
        np.testing.assert_array_equal(ticks, np.round(ticks))
    plots.plt.close(fig)


@pytest.mark.parametrize("n, shown", [(1, [1]), (4, [1, 2, 4]), (10, [1, 5, 10]), (7, [1, 4, 7])])
def test_line_plots_show_the_first_middle_and_last_body_by_default(n, shown):
    """`plot_errors` and `plot_tracking` follow n (the first, the middle and the last body),
    not the paper's bodies 1, 5, 10 (for n = 4 those drew body 1 alone)."""
    t = np.linspace(0.0, 3.0, 30)
    y = np.sin(np.outer(t, np.arange(1, n + 1)))
    fig = plots.plot_errors(t, y, np.zeros(n))
    assert [ln.get_label() for ln in fig.axes[0].get_lines()] == [f"$e_{{{i}}}$" for i in shown]
    plots.plt.close(fig)
    fig = plots.plot_tracking(t, 1e-6 * y, 1e-5 * y, 1e-5, 2e-4)
    labels = [ln.get_label() for ln in fig.axes[0].get_lines()]
    assert labels[: len(shown)] == [f"$e_{{a,{i}}}$" for i in shown]
    plots.plt.close(fig)


# --- every figure for n = 1 ... 1000 (issue 25) --------------------------------------------

NS = (1, 2, 4, 10, 11, 300, 1000)


@pytest.fixture
def strict():
    """Warnings are errors (at build and at draw time); the test leaves no figure open."""
    before = set(plots.plt.get_fignums())
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        yield
    left = sorted(set(plots.plt.get_fignums()) - before)
    for k in left:
        plots.plt.close(k)
    assert not left, f"figures left open: {left}"


def _run(n, T=200, t1=25.0):
    t = np.linspace(0.0, t1, T)
    y = np.sin(np.outer(t, np.arange(1, n + 1)) / n) * np.exp(-t / 5)[:, None]
    return t, y


def _shown(fig):
    """The bodies named by the legends' line labels: `$..._{i}$` -> i, in drawing order."""
    out = []
    for ax in fig.axes:
        for ln in ax.get_lines():
            m = re.fullmatch(r"\$.*_\{(?:a,)?(\d+)\}\$", ln.get_label())
            if m:
                out.append(int(m.group(1)))
    return out


def _maps(fig):
    """The colour maps of the plot axes (a colour bar draws one too)."""
    return [
        c for ax in fig.axes if not hasattr(ax, "_colorbar")
        for c in ax.collections if isinstance(c, QuadMesh)
    ]  # fmt: skip


def _done(fig):
    """Draw (draw-time warnings fail under `strict`), check the labels (an x label on one of
    the axes sharing x), close."""
    fig.canvas.draw()
    for ax in fig.axes:
        if hasattr(ax, "_colorbar"):
            assert "(" in ax.get_ylabel(), ax.get_ylabel()
        else:
            shared = ax.get_shared_x_axes().get_siblings(ax)
            assert any(a.get_xlabel() for a in shared) and ax.get_ylabel(), ax.get_title()
    plots.plt.close(fig)


@pytest.mark.parametrize("n", NS)
def test_time_histories_follow_n(n, strict):
    """Angles and torques: the paper's groups (n = 10), two halves (n <= 10; one panel for
    n = 1), else one colour map over body index and t; errors: `default_bodies(n)`."""
    t, y = _run(n)
    for fig in (plots.plot_angles(t, y), plots.plot_torques(t, 10 * y)):
        if n > plots.MAX_LINES:
            (mesh,) = _maps(fig)
            assert mesh.get_array().size == len(t) * n
            assert fig.axes[0].get_ylabel() == "body index" and not fig.axes[0].get_lines()
        else:
            assert not _maps(fig)
            panels = [ax for ax in fig.axes if ax.get_lines()]
            assert len(panels) == (1 if n == 1 else 2)
            every = [1, 3, 5, 7, 9, 10] if n == 10 else list(range(1, n + 1))
            assert _shown(fig) == every  # each body once, no empty panel
        _done(fig)
    fig = plots.plot_errors(t, y, np.zeros(n))
    if n > plots.MAX_LINES:
        assert _maps(fig)[0].get_array().size == len(t) * n and not _shown(fig)
    else:
        assert _shown(fig) == plots.default_bodies(n) and not _maps(fig)
        (ins,) = fig.axes[0].child_axes
        assert ins.get_title() == "20–25 s" and len(ins.get_lines()) == len(_shown(fig))
    _done(fig)


@pytest.mark.parametrize("n", NS)
def test_bodies_given_are_lines_for_any_n(n, strict):
    t, y = _run(n)
    ends = sorted({1, n})
    fig = plots.plot_errors(t, y, np.zeros(n), bodies=[n, 1, n])  # duplicates drawn once
    assert _shown(fig) == ends[::-1] and not _maps(fig)
    _done(fig)
    fig = plots.plot_angles(t, y, groups=((1,), (n,)))
    assert _shown(fig) == [1, n] and not _maps(fig)
    _done(fig)


@pytest.mark.parametrize("n", NS)
def test_a_body_out_of_range_is_an_error_naming_the_argument(n, strict):
    """Body numbers run from 1 to n: 0, n + 1, a non-integer or none at all is a ValueError
    that names the argument (they used to be dropped, and 0 drew body n as `e_0`)."""
    t, y = _run(n, T=20)
    for bad in ([0], [n + 1], [1, n + 1], [1.0], []):
        for call, name in (
            (lambda b: plots.plot_errors(t, y, 0.0, bodies=b), "bodies"),
            (lambda b: plots.plot_tracking(t, y, y, 1.0, 1.0, bodies=b), "bodies"),
            (lambda b: plots.plot_singular_manifold(t, t + 1, t + 1, t, y, bodies=b), "bodies"),
            (lambda b: plots.plot_angles(t, y, groups=((1,), b)), "groups"),
            (lambda b: plots.plot_torques(t, y, groups=(b,)), "groups"),
        ):
            with pytest.raises(ValueError, match=rf"^{name}: .*n = {n}\b"):
                call(bad)
    with pytest.raises(ValueError, match="^groups: "):
        plots.plot_angles(t, y, groups=(1, 2))  # one flat tuple, not tuples of bodies
    with pytest.raises(ValueError, match="^theta: "):
        plots.plot_angles(t[:-1], y)
    plots.plt.close("all")  # a figure may be open when the check fails late


@pytest.mark.parametrize("n", NS)
def test_tracking_follows_n(n, strict):
    """`default_bodies(n)`, and the maximum over all n bodies where bodies are left out: no
    body beyond the shown ones can leave the Eq. (45) bound unseen."""
    t, y = _run(n)
    shown = plots.default_bodies(n)
    fig = plots.plot_tracking(t, 1e-6 * y, 1e-5 * y, 1e-5, 2e-4)
    assert _shown(fig) == shown * 2
    for ax, scale in zip(fig.axes, (1e-6, 1e-5), strict=True):
        envelope = [ln for ln in ax.get_lines() if ln.get_label().startswith(r"$\max_i")]
        assert len(envelope) == (len(shown) < n)
        if envelope:
            assert f"({n} bodies)" in envelope[0].get_label()
            np.testing.assert_allclose(envelope[0].get_ydata(), scale * np.abs(y).max(axis=1))
    _done(fig)


@pytest.mark.parametrize("n", (1, 4, 1000))
def test_singular_manifold_torques_follow_n(n, strict):
    t, y = _run(n)
    fig = plots.plot_singular_manifold(t, np.abs(np.sin(t)) + 1e-3, np.exp(-t), np.cos(t), y)
    assert _shown(fig) == plots.default_bodies(n) * 2  # whole run and zoom
    _done(fig)


@pytest.mark.parametrize("n", NS)
def test_configuration_draws_every_body(n, strict, tmp_path):
    """One patch per body; a dot per hinge up to n = MAX_HINGE_MARKS (the bodies of longer
    chains are a few pixels wide: the dashed hinge line alone); pivot and tip."""
    p = px.paper_pendulum(n)
    theta = np.linspace(0.0, 2.5, n)
    fig = plots.plot_configuration(p, theta)
    ax = fig.axes[0]
    assert len(ax.patches) == n
    hinges = np.asarray(px.hinge_positions(p, theta))
    dots = [ln for ln in ax.get_lines() if ln.get_marker() == "o" and ln.get_color() == "C3"]
    assert len(dots) == (1 < n <= plots.MAX_HINGE_MARKS)
    for ln in dots:
        np.testing.assert_allclose(np.column_stack(ln.get_data()), hinges[1:-1])
    # the last body: its outline turned by theta_n about its upper hinge
    c, s = np.cos(theta[-1]), np.sin(theta[-1])
    turned = np.asarray(p.outline[-1]) @ np.array([[c, -s], [s, c]]).T + hinges[-2]
    np.testing.assert_allclose(ax.patches[-1].get_xy()[: len(turned)], turned, atol=1e-12)
    _done(fig)
    if n <= 10:  # given a path: saved and closed (`strict` finds no figure left open)
        plots.plot_configuration(p, theta, path=tmp_path / "c.png")
        assert (tmp_path / "c.png").stat().st_size > 0


@pytest.mark.parametrize("n", (1, 4, 300))
def test_a_gif_frame_moved_is_the_frame_drawn(n, strict):
    """`animate` moves the first frame's artists (one collection of bodies): the moved frame
    is the frame drawn afresh, pixel for pixel."""
    p = px.paper_pendulum(n)
    a, b = np.linspace(0.0, 2.5, n), np.linspace(-1.0, 0.5, n)
    images = []
    for first in (a, b):
        fig, ax = plots.plt.subplots(figsize=(3, 3))
        plots._frame_limits(ax, p)
        move = plots._draw(ax, p, first, patches=False)
        assert len(ax.collections) == 1 and not ax.patches
        if first is a:
            move(b, np.asarray(px.hinge_positions(p, b)))
        fig.canvas.draw()
        images.append(np.asarray(fig.canvas.buffer_rgba()).copy())
        plots.plt.close(fig)
    np.testing.assert_array_equal(images[0], images[1])


@pytest.mark.parametrize("n", (1, 2, 11, 1000))
def test_animation_for_any_n(n, strict, tmp_path):
    from PIL import Image

    p = px.paper_pendulum(n)
    t, y = _run(n, T=50, t1=0.5)
    path = plots.animate(p, t, y + np.linspace(0.0, 2.5, n), tmp_path / "a.gif", fps=10)
    with Image.open(path) as im:
        assert im.n_frames == 6  # 0.5 s at 10 frames per second, both ends
        first = np.asarray(im.convert("RGB"))
        im.seek(im.n_frames - 1)
        assert not np.array_equal(first, np.asarray(im.convert("RGB")))  # it moves


@pytest.mark.parametrize("n, uncertain", [(n, False) for n in NS] + [(1, True), (1000, True)])
def test_before_after_for_any_n(n, uncertain, strict):
    """Every body's torque up to n = MAX_LINES, else the maximum over the bodies; an error of
    exactly 0 (e_a at t = 0) is a gap on the log axis, not a fall to 1e-300."""
    t, y = _run(n)
    runs = [SimpleNamespace(t=t, V=np.exp(-k * t), Q_c=q * y, e=1e-6 * y, theta=y)
            for k, q in ((1, 10.0), (2, 5.0))]  # fmt: skip
    res = SimpleNamespace(initial_gains={"alpha": 1.0}, gains={"alpha": 2.0}, names=("alpha",))
    fig = plots.plot_before_after(*runs, res, uncertain)
    torques = [ln for ln in fig.axes[1].get_lines() if len(ln.get_xdata())]
    if n > plots.MAX_LINES:
        assert len(torques) == 2 and fig.axes[1].get_ylabel().startswith(r"$\max_i")
        np.testing.assert_allclose(torques[0].get_ydata(), 10 * np.abs(y).max(axis=1))
    else:
        assert len(torques) == 2 * n and fig.axes[1].get_ylabel() == "$Q^C$ (N m)"
    fig.canvas.draw()
    assert fig.axes[2].get_ylim()[0] > 1e-30
    _done(fig)


def test_lyapunov_and_sweep_figures_draw_cleanly(strict):
    """Neither depends on n (V is a scalar; a sweep's stats are per sample): one sample."""
    samples = 1
    t = np.linspace(0.0, 25.0, 200)
    _done(plots.plot_lyapunov(t, 3 * np.exp(-t), 1.0, V_other=2 * np.exp(-t)))
    rng = np.random.default_rng(1)
    stats = {
        "success": np.ones(samples, bool), "within_bounds": np.ones(samples, bool),
        "max_abs_e": rng.uniform(1e-11, 1e-10, samples),
        "max_abs_edot": rng.uniform(1e-10, 1e-9, samples),
        "beta_required": rng.uniform(50, 100, samples),
    }  # fmt: skip
    res = px.SweepResult(1e-5, 2e-4, 1e5, 1e-4, 1.0, 1, 1, params={}, stats=stats)
    fig = plots.plot_sweep(res)
    assert sum(ax.patches[0].get_data()[0].sum() for ax in fig.axes) == 3 * samples
    _done(fig)
