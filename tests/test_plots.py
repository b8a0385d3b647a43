"""The figures a user opens: every axis labelled, counts on integer ticks."""

import numpy as np
import pytest

import pendax as px
from pendax import plots


def _labelled(fig):
    for ax in fig.axes:
        assert ax.get_xlabel() and ax.get_ylabel(), ax.get_title()


def test_configuration_and_animation_frames_have_labelled_axes(tmp_path):
    p = px.paper_pendulum(3)
    _labelled(plots.plot_configuration(p, np.zeros(3)))
    # the GIF's frames are drawn on the same axes setup (_frame_limits): check one frame
    fig = plots.plt.figure()
    ax = fig.add_subplot()
    plots._frame_limits(ax, p)
    _labelled(fig)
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
    res = px.SweepResult({}, stats, 1e-5, 2e-4, 1e5, 1e-4, 1.0, 1, 1)
    fig = plots.plot_sweep(res)
    _labelled(fig)
    fig.canvas.draw()
    for ax in fig.axes:
        ticks = ax.get_yticks()
        np.testing.assert_array_equal(ticks, np.round(ticks))


@pytest.mark.parametrize("n, shown", [(1, [1]), (4, [1, 2, 4]), (10, [1, 5, 10]), (7, [1, 4, 7])])
def test_line_plots_show_the_first_middle_and_last_body_by_default(n, shown):
    """`plot_errors` and `plot_tracking` follow n (the first, the middle and the last body),
    not the paper's bodies 1, 5, 10 (for n = 4 those drew body 1 alone)."""
    from pendax import plots

    t = np.linspace(0.0, 3.0, 30)
    y = np.sin(np.outer(t, np.arange(1, n + 1)))
    fig = plots.plot_errors(t, y, np.zeros(n))
    assert [ln.get_label() for ln in fig.axes[0].get_lines()] == [f"$e_{{{i}}}$" for i in shown]
    plots.plt.close(fig)
    fig = plots.plot_tracking(t, 1e-6 * y, 1e-5 * y, 1e-5, 2e-4)
    labels = [ln.get_label() for ln in fig.axes[0].get_lines()]
    assert labels[: len(shown)] == [f"$e_{{a,{i}}}$" for i in shown]
    plots.plt.close(fig)
