"""The report: the table beside the paper's numbers and the pooling of seeds per experiment."""

import numpy as np
import pytest
from helpers import results_row

from spmt_rl.experiments.presets import PRESETS
from spmt_rl.experiments.report import PAPER, aggregate_seeds, judged_over, report_table


def test_paper_numbers():
    assert PAPER == {"exp1": (0.2399, 0.2380), "exp2": (0.2337, 0.2305), "exp3": (0.1598, 0.1419)}


def test_report_table_has_paper_numbers():
    rows = [
        {"name": "exp1-seed0", "expected_at_-0.5": 0.25, "incurred_at_-0.5": 0.2612345,
         "mean_cost_covered": 0.3, "mean_cost_between": 0.35},
        {"name": "cartpole-exp3", "expected_at_-0.5": 0.17, "incurred_at_-0.5": 0.15,
         "mean_cost_covered": 0.4, "mean_cost_between": None},
        {"name": "other", "expected_at_-0.5": 0.5, "incurred_at_-0.5": 0.5,
         "mean_cost_covered": 0.5, "mean_cost_between": 0.5},
    ]  # fmt: skip
    table = report_table(rows)
    lines = table.splitlines()
    exp1 = next(line for line in lines if line.startswith("exp1-seed0"))
    assert "0.2399" in exp1 and "0.2380" in exp1 and "0.2612" in exp1
    exp3 = next(line for line in lines if line.startswith("cartpole-exp3"))
    assert "0.1598" in exp3 and "0.1419" in exp3 and exp3.split()[-1] == "-"
    other = next(line for line in lines if line.startswith("other"))
    assert other.split()[2] == "-" and other.split()[4] == "-"
    assert "0.2337" not in table  # no exp2 row


def test_aggregate_seeds_pools_each_experiment_over_its_seeds():
    rows = [
        results_row("cartpole-exp1", 1, 0.20, [0.9, 0.35, 0.25, 0.20, 0.1]),
        results_row("cartpole-exp3", 0, 0.50, [0.9, 0.5, 0.5, 0.5, 0.9]),
        results_row("cartpole-exp1", 0, 0.30, [0.9, 0.25, 0.35, 0.30, 0.9]),
        results_row("cartpole-exp1", 2, 0.40, [0.9, 0.30, 0.30, 0.40, 0.2], policy_restarts=3),  # another experiment
        results_row("other", 0, 0.40, [0.9, 0.30, 0.30, 0.40, 0.2]),  # not a preset: off the agent's defaults
    ]
    groups = aggregate_seeds(rows)
    # labelled by the settings that differ from the preset's own (cartpole-exp1 runs 150 iterations)
    assert [g["group"] for g in groups] == ["cartpole-exp1", "cartpole-exp3", "cartpole-exp1 policy_restarts=3",
                                            "other policy_iters=150"]
    g = groups[0]
    assert g["seeds"] == [0, 1] and g["n"] == 2  # in seed order, whatever the order given
    np.testing.assert_allclose(g["seed_curves"][0], [0.9, 0.25, 0.35, 0.30, 0.9])  # seed 0's, with its seed
    assert g["mean_cost_covered_mean"] == pytest.approx(0.25)
    assert (g["mean_cost_covered_min"], g["mean_cost_covered_max"]) == (0.20, 0.30)
    assert g["incurred_at_-0.5_mean"] == pytest.approx(0.05)
    np.testing.assert_allclose(g["seed_mean_curve"], [0.9, 0.30, 0.30, 0.25, 0.5])
    # The claim is about the seed-averaged curve: its worst covered target (|tau| <= 1.2), not the
    # mean of each seed's worst target (0.375 here) and not the uncovered -1.5 / +1.5.
    assert g["max_seed_mean_covered"] == pytest.approx(0.30)
    assert g["worst_covered_target"] == -1.0  # tied with 0 m: the first
    assert groups[2]["seeds"] == [2] and groups[2]["max_seed_mean_covered"] == pytest.approx(0.40)
    assert groups[2]["worst_covered_target"] == 1.0
    # seeds meeting each criterion: seed 0's worst covered target is 0.35, seed 1's 0.35 too; covered means 0.3, 0.2
    assert g["meets"] == {"every covered target <= 0.3": 0, "covered mean <= 0.3": 2}
    assert groups[2]["meets"] == {"every covered target <= 0.3": 0, "covered mean <= 0.3": 0}
    table = report_table(rows)
    pooled = next(line for line in table.splitlines() if line.startswith("cartpole-exp1  "))
    assert "0.2500 [0.2000, 0.3000]" in pooled and pooled.split()[1] == "0,1" and "0.3000 (at -1)" in pooled
    assert pooled.split()[-2:] == ["0/2", "2/2"]


def test_aggregate_seeds_rejects_a_run_given_twice_and_tolerates_missing_numbers():
    a = results_row("cartpole-exp1", 0, 0.3, [0.9, 0.25, 0.35, 0.30, 0.9])
    with pytest.raises(ValueError, match="more than once"):
        aggregate_seeds([a, dict(a)])
    b = dict(results_row("cartpole-exp1", 1, 0.3, [0.9, 0.25, 0.35, 0.30, 0.9]), mean_cost_between=None)
    del b["generalisation"]
    (g,) = aggregate_seeds([a, b])
    assert g["mean_cost_between_mean"] is None and "seed_mean_curve" not in g
    assert g["mean_cost_covered_mean"] == pytest.approx(0.3)


def test_a_run_recorded_before_a_setting_existed_had_its_default():
    """A run whose ``config`` lacks a setting ran before the setting existed, with the agent's default: a
    preset that now sets it otherwise makes that run another experiment."""
    curve = [0.9, 0.3, 0.3, 0.3, 0.9]
    old = results_row("cartpole-exp1", 0, 0.3, curve)
    for k in ("beam_size", "beam_trials", "target_curriculum"):
        del old["config"][k]
    new = results_row("cartpole-exp1", 0, 0.3, curve)
    assert PRESETS["cartpole-exp1"].agent.beam_size > 1  # the preset sets a beam; its default is none
    groups = [g["group"] for g in aggregate_seeds([new, old])]
    assert groups == ["cartpole-exp1", "cartpole-exp1 beam_size=1 beam_trials=0"]


def test_runs_with_another_policy_xi_or_targets_are_other_experiments():
    """Only the seed and the free-form notes may differ within one experiment; training targets that grew by
    target proposal still belong to the preset's experiment."""
    curve = [0.9, 0.3, 0.3, 0.3, 0.9]
    five = [[-1.0], [-0.5], [0.0], [0.5], [1.0]]
    xi = [[0.010000000000000002, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0]]
    rows = [
        {**results_row("cartpole-exp1", 0, 0.3, curve, target_cov=xi, policy="rbf"), "training_targets": five},
        {**results_row("cartpole-exp1", 1, 0.3, curve, target_cov=xi, policy="affine"), "training_targets": five},
        {**results_row("cartpole-exp1", 2, 0.3, curve, target_cov=np.zeros((4, 4)).tolist()),
         "training_targets": five},
        {**results_row("cartpole-exp1", 3, 0.3, curve), "training_targets": [[0.0]]},
        {**results_row("cartpole-exp1", 4, 0.3, curve), "training_targets": [*five, [1.5]]},
        {**results_row("cartpole-auto", 0, 0.3, curve), "training_targets": [*five, [1.5], [-1.5]]},
        {**results_row("cartpole-auto", 1, 0.3, curve), "training_targets": five},
    ]
    groups = {g["group"]: g["seeds"] for g in aggregate_seeds(rows)}
    assert groups.pop("cartpole-exp1") == [0]
    assert groups.pop("cartpole-exp1 policy=affine") == [1]
    assert [k.split()[1][:11] for k in groups if k.startswith("cartpole-exp1")] == ["target_cov=", "training_ta",
                                                                                   "training_ta"]
    assert groups["cartpole-auto"] == [0, 1]


def test_each_experiment_is_judged_over_its_own_range():
    """A run records the range its preset judges it over (``covered``); the pooled worst covered target uses it."""
    curve = [0.9, 0.3, 0.3, 0.3, 0.8]  # at -1.5, -1, 0, 1, 1.5
    wide = [{**results_row("cartpole-auto", s, 0.3, curve), "covered": 1.5} for s in (0, 1)]
    narrow = [results_row("cartpole-exp1", s, 0.3, curve) for s in (0, 1)]  # no record: the default, 1.2
    g_wide, g_narrow = aggregate_seeds(wide + narrow)
    assert (g_wide["covered"], g_wide["max_seed_mean_covered"]) == (1.5, pytest.approx(0.9))
    assert (g_narrow["covered"], g_narrow["max_seed_mean_covered"]) == (1.2, pytest.approx(0.3))
    with pytest.raises(ValueError, match="mixes judged ranges"):
        aggregate_seeds([wide[0], {**wide[1], "covered": 1.2}])


def test_runs_judged_over_another_range():
    """``judged_over`` recomputes the covered numbers from the per-target costs, as the evaluation does, so
    experiments with different judged ranges can be compared over one."""
    curve = [0.9, 0.3, 0.2, 0.3, 0.8]  # at -1.5, -1, 0, 1, 1.5
    narrow = results_row("cartpole-exp1", 0, 0.2667, curve)
    wide = judged_over(narrow, 1.5)
    assert wide["covered"] == 1.5
    assert wide["mean_cost_covered"] == pytest.approx(0.5) and wide["max_cost_covered"] == pytest.approx(0.9)
    assert "covered" not in narrow  # the row itself is not changed
    assert narrow["max_cost_covered"] == pytest.approx(0.3) and wide["mean_cost_between"] == narrow["mean_cost_between"]
    again = judged_over(wide, 1.2)
    assert (again["mean_cost_covered"], again["max_cost_covered"]) == (pytest.approx(0.8 / 3), pytest.approx(0.3))
    assert judged_over(narrow, 1)["max_cost_covered"] == pytest.approx(0.3)  # the edge counts (|tau| <= 1)
    (g,) = aggregate_seeds([judged_over(results_row("cartpole-exp1", s, 0.27, curve), 1.5) for s in (0, 1)])
    assert g["covered"] == 1.5 and g["max_seed_mean_covered"] == pytest.approx(0.9)
    assert g["meets"] == {"every covered target <= 0.3": 0, "covered mean <= 0.3": 0}


@pytest.mark.parametrize(("covered", "error"), [(0.0, ValueError), (-1.0, ValueError), (float("nan"), ValueError),
                                                (float("inf"), ValueError), (True, TypeError), ("1.5", TypeError)])
def test_judged_over_rejects_a_bad_range(covered, error):
    with pytest.raises(error, match="covered must be a positive number"):
        judged_over(results_row("cartpole-exp1", 0, 0.3, [0.9, 0.3, 0.2, 0.3, 0.8]), covered)


def test_judged_over_needs_per_target_costs_inside_the_range():
    row = results_row("cartpole-exp1", 0, 0.3, [0.9, 0.3, 0.2, 0.3, 0.8])
    with pytest.raises(ValueError, match="no test target lies in"):
        judged_over({**row, "generalisation": {"targets": [-1.5, 1.5], "mean_cost_per_step": [0.9, 0.8]}}, 1.2)
    del row["generalisation"]
    with pytest.raises(ValueError, match="evaluate it with --generalisation"):
        judged_over(row, 1.5)


def test_report_command_judges_every_run_over_the_range_given(tmp_path, capsys):
    """``spmt-rl report --covered M``: both tables use the range given, for every run."""
    import json

    from spmt_rl.experiments.cli import main

    curve = [0.9, 0.3, 0.2, 0.3, 0.8]
    for s in (0, 1):
        (tmp_path / f"seed{s}").mkdir()
        (tmp_path / f"seed{s}" / "results.json").write_text(json.dumps(results_row("cartpole-exp1", s, 0.27, curve)))
    assert main(["report", str(tmp_path), "--covered", "1.5"]) == 0
    pooled = next(line for line in capsys.readouterr().out.splitlines() if line.startswith("cartpole-exp1  "))
    assert pooled.split()[3:6] == ["1.5", "0.5000", "[0.5000,"] and pooled.split()[-2:] == ["0/2", "0/2"]
    assert main(["report", str(tmp_path)]) == 0  # without it, the run's own range (the default 1.2 here)
    pooled = next(line for line in capsys.readouterr().out.splitlines() if line.startswith("cartpole-exp1  "))
    assert pooled.split()[3] == "1.2" and pooled.split()[-2:] == ["2/2", "2/2"]
    for bad in ("0", "-1", "nan", "inf"):
        with pytest.raises(SystemExit):
            main(["report", str(tmp_path), "--covered", bad])


def test_figure4_curves_are_pooled_per_experiment_and_drawn():
    """Each run's predicted and incurred cost per step at -0.5 m (``curves_at_-0.5``) are pooled per experiment
    and drawn one panel each; runs evaluated before the curves were recorded have none, and say so."""
    from spmt_rl.experiments.figures import comparison_figure4, figure4_curves

    incurred = np.array([[0.9, 0.5, 0.1], [0.7, 0.3, 0.1]])  # (R, H)
    four = figure4_curves([0.8, 0.4, 0.2], [0.04, -1e-18, 0.0], incurred, dt=0.1)
    assert four["expected_cost_sd"] == pytest.approx([0.2, 0.0, 0.0])  # a round-off negative variance is 0
    assert four["incurred_cost"] == pytest.approx([0.8, 0.4, 0.1])
    assert four["incurred_cost_sd"] == pytest.approx([np.sqrt(0.02), np.sqrt(0.02), 0.0])
    assert (four["rollouts"], four["dt"]) == (2, 0.1)
    assert figure4_curves([0.8], [0.0], [[0.5]], 0.1)["incurred_cost_sd"] == [0.0]  # one rollout: no spread
    curve = [0.9, 0.3, 0.2, 0.3, 0.8]
    rows = [{**results_row("cartpole-exp1", s, 0.27, curve),
             "curves_at_-0.5": figure4_curves([0.8, 0.4, 0.2 + s], [0, 0, 0], incurred, 0.1)} for s in (0, 1)]
    old = results_row("cartpole-exp3", 0, 0.4, curve)  # no curves
    g1, g3 = aggregate_seeds([*rows, old])
    np.testing.assert_allclose(g1["expected_curves_at_-0.5"], [[0.8, 0.4, 0.2], [0.8, 0.4, 1.2]])
    np.testing.assert_allclose(g1["incurred_curves_at_-0.5"], [[0.8, 0.4, 0.1]] * 2)
    assert g1["dt"] == 0.1 and "expected_curves_at_-0.5" not in g3
    fig = comparison_figure4([g1, g3])
    assert len(fig.axes) == 1 and fig.axes[0].get_title().startswith("cartpole-exp1")
    assert "band: seed range" in fig._suptitle.get_text()
    np.testing.assert_allclose(fig.axes[0].lines[0].get_ydata(), [0.8, 0.4, 0.7])  # the seed mean
    with pytest.raises(ValueError, match="evaluate its runs again with --generalisation"):
        comparison_figure4([g3])
