"""The figures a user opens: every axis labelled, counts on integer ticks."""

import numpy as np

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
