"""Figures of the cart-pole experiment: Figure 3 (cost per test target), Figure 4 (predicted against
incurred cost), the filmstrip, and the comparison of experiments over seeds."""

import numpy as np
import pytest
from helpers import FakeAgent, results_row, zero_policy

from spmt_rl.envs.cartpole import SPMTCartPoleEnv
from spmt_rl.experiments.cartpole import TEST_TARGETS, filmstrip
from spmt_rl.experiments.figures import comparison_figure, figure3, figure4
from spmt_rl.experiments.report import aggregate_seeds

H = 10


def test_figure3_bars_colours_and_bells(tmp_path):
    rng = np.random.default_rng(1)
    n = len(TEST_TARGETS)
    results = {
        "targets": TEST_TARGETS.tolist(),
        "mean_cost_per_step": rng.uniform(0.1, 0.9, n).tolist(),
        "stderr95": rng.uniform(0, 0.05, n).tolist(),
    }
    train = [-1.0, -0.5, 0.0, 0.5, 1.0]
    fig = figure3(results, train, target_sd=0.1, title="exp1")
    ax = fig.axes[0]
    bars = ax.patches
    assert len(bars) == n
    np.testing.assert_allclose([b.get_height() for b in bars], results["mean_cost_per_step"])
    red = [b.get_x() + b.get_width() / 2 for b in bars if b.get_facecolor()[0] > 0.8 and b.get_facecolor()[1] < 0.3]
    np.testing.assert_allclose(red, train, atol=1e-9)
    bells = [line for line in ax.lines if line.get_gid() == "bell"]
    assert len(bells) == 5
    np.testing.assert_allclose(max(bells[2].get_ydata()), 0.2, rtol=1e-3)
    assert abs(bells[2].get_xdata()[np.argmax(bells[2].get_ydata())]) < 0.01
    assert ax.get_xlabel() and ax.get_ylabel()
    fig.savefig(tmp_path / "fig3.png")
    assert (tmp_path / "fig3.png").stat().st_size > 1000
    fig_plain = figure3(results, np.array(train)[:, None])
    assert not [line for line in fig_plain.axes[0].lines if line.get_gid() == "bell"]


def test_figure4_lines_and_bands(tmp_path):
    rng = np.random.default_rng(2)
    mean, var = rng.uniform(0.2, 0.8, (1, H)), rng.uniform(0, 0.01, (1, H))
    incurred = rng.uniform(0, 1, (5, H))
    fig = figure4(mean, var, incurred, 0.1, title="tau = -0.5")
    ax = fig.axes[0]
    assert len(ax.lines) == 2 and len(ax.collections) == 2
    np.testing.assert_allclose(ax.lines[0].get_ydata(), mean[0])
    np.testing.assert_allclose(ax.lines[1].get_ydata(), incurred.mean(0))
    np.testing.assert_allclose(ax.lines[1].get_xdata(), 0.1 * np.arange(1, H + 1))
    fig.savefig(tmp_path / "fig4.png")
    assert (tmp_path / "fig4.png").stat().st_size > 1000


def test_filmstrip_shape_and_first_frame():
    img = filmstrip(zero_policy, 0.5, seed=3, frames=3)
    env = SPMTCartPoleEnv(render_mode="rgb_array")
    env.reset(seed=3, options={"target": 0.5})
    first = env.render()
    assert img.dtype == np.uint8 and img.shape == (first.shape[0], 3 * first.shape[1], 3)
    np.testing.assert_array_equal(img[:, : first.shape[1]], first)
    assert not np.array_equal(img[:, -first.shape[1] :], first)  # the pole has swung
    agent_img = filmstrip(FakeAgent(0.0, 0.0), 0.5, seed=3, frames=3)  # an agent works like its policy
    np.testing.assert_array_equal(agent_img, img)


FIVE = [-1.0, -0.5, 0.0, 0.5, 1.0]  # the presets' training targets


def test_comparison_figure_draws_each_experiment_with_its_seed_range(tmp_path):
    rows = [
        dict(results_row("cartpole-exp1", 0, 0.30, [0.9, 0.25, 0.35, 0.30, 0.9]), training_targets=FIVE),
        dict(results_row("cartpole-exp1", 1, 0.20, [0.7, 0.35, 0.25, 0.20, 0.1]), training_targets=FIVE),
        dict(results_row("cartpole-exp3", 0, 0.50, [0.9, 0.5, 0.5, 0.5, 0.9]), training_targets=FIVE),
    ]
    fig = comparison_figure(aggregate_seeds(rows))
    ax = fig.axes[0]
    curves = [ln for ln in ax.get_lines() if ln.get_gid() is None and len(ln.get_xdata()) == 5]
    np.testing.assert_allclose(curves[0].get_ydata(), [0.8, 0.30, 0.30, 0.25, 0.5])  # the seed average
    np.testing.assert_allclose(curves[1].get_ydata(), [0.9, 0.5, 0.5, 0.5, 0.9])
    marks = [ln for ln in ax.get_lines() if ln.get_gid() == "train"]
    np.testing.assert_allclose(marks[0].get_xdata(), [-1.0, 0.0, 1.0])
    np.testing.assert_allclose(marks[0].get_ydata(), [0.30, 0.30, 0.25])
    np.testing.assert_allclose(marks[1].get_xdata(), [-1.0, 0.0, 1.0])  # the training targets among the test targets
    assert len(ax.collections) == 1  # a seed band only where there are several seeds
    band = ax.collections[0].get_paths()[0].vertices
    assert band[:, 1].min() == pytest.approx(0.1) and band[:, 1].max() == pytest.approx(0.9)
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["cartpole-exp1 (2 seeds)", "cartpole-exp3 (1 seed)"]
    fig.savefig(tmp_path / "f.png")
    assert (tmp_path / "f.png").stat().st_size > 1000
    with pytest.raises(ValueError, match="no experiment has per-target curves"):
        comparison_figure([{"group": "x", "n": 1}])
