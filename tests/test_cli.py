"""The ``spmt-rl`` command and run directories: train, evaluate, report, resume, independent controllers."""

import json
from dataclasses import replace

import gymnasium as gym
import numpy as np
import pytest

from spmt_rl.agents import SPMTPILCO
from spmt_rl.experiments import presets, runs
from spmt_rl.experiments.cli import main, report


def test_cli_train_evaluate_and_resume(tmp_path):
    run = tmp_path / "run"
    assert main(["train", "--preset", "cartpole-tiny", "--run-dir", str(run), "--trials", "2", "--no-progress"]) == 0
    assert (run / "checkpoint.pt").exists() and (run / "preset.json").exists()
    assert main(["evaluate", str(run), "--rollouts", "2"]) == 0
    out = json.loads((run / "evaluation.json").read_text())
    assert set(out["targets"]) == {"-0.50", "+0.50"}
    assert all(0 <= r["mean_cost_per_step"] <= 1 for r in out["targets"].values())
    # the paper's protocol: 31 test targets, figures, results.json, and the report beside the paper
    assert main(["evaluate", str(run), "--rollouts", "2", "--generalisation"]) == 0
    res = json.loads((run / "results.json").read_text())
    assert len(res["generalisation"]["mean_cost_per_step"]) == 31 and res["trials"] == 2
    assert 0 <= res["mean_cost_covered"] <= res["max_cost_covered"] <= 1
    cost, tt = np.array(res["generalisation"]["mean_cost_per_step"]), np.array(res["generalisation"]["targets"])
    assert res["covered"] == 1.2 and res["max_cost_covered"] == pytest.approx(cost[np.abs(tt) <= 1.2 + 1e-9].max())
    for name in ("figure3.png", "figure4.png", "filmstrip_tau+0.3.png"):
        assert (run / "figures" / name).stat().st_size > 1000
    # Figure 4's numbers: their means over the horizon are the scalars of the same evaluation
    four = res["curves_at_-0.5"]
    assert len(four["expected_cost"]) == len(four["incurred_cost"]) == res["config"]["horizon"] == 10
    assert np.mean(four["expected_cost"]) == pytest.approx(res["expected_at_-0.5"], rel=1e-12)
    assert np.mean(four["incurred_cost"]) == pytest.approx(res["incurred_at_-0.5"], rel=1e-12)
    assert four["rollouts"] == res["generalisation"]["rollouts"]
    assert min(four["expected_cost_sd"]) >= 0 and min(four["incurred_cost_sd"]) >= 0
    table = report([run], figure=tmp_path / "cmp" / "figure3_all.png", figure4=tmp_path / "cmp" / "figure4_all.png")
    assert (tmp_path / "cmp" / "figure3_all.png").stat().st_size > 1000
    assert (tmp_path / "cmp" / "figure4_all.png").stat().st_size > 1000
    assert res["name"] in table and "0.2399" not in table  # a tiny preset has no paper numbers
    # the run is named by its directory and carries the agent's settings, which tell experiments apart
    assert res["name"] == "run" and res["preset"] == "cartpole-tiny" and "seed" not in res["config"]
    cfg = SPMTPILCO.load(run / "checkpoint.pt", gym.make("SPMTCartPole-v0")).config
    assert res["config"]["policy_iters"] == cfg.policy_iters
    assert "cartpole-tiny" in table.split("experiment")[-1]  # the pooled table
    assert main(["train", "--preset", "cartpole-tiny", "--run-dir", str(run), "--trials", "3", "--no-progress"]) == 0
    assert len(SPMTPILCO.load(run / "checkpoint.pt", gym.make("SPMTCartPole-v0")).rollouts) == 3


def test_cli_overrides_reach_a_new_run_and_are_saved(tmp_path):
    run = tmp_path / "run"
    argv = ["train", "--preset", "cartpole-tiny", "--run-dir", str(run), "--trials", "1", "--no-progress"]
    assert main([*argv, "--seed", "4", "--policy-iters", "3", "--squash", "sat"]) == 0
    cfg = SPMTPILCO.load(run / "checkpoint.pt", gym.make("SPMTCartPole-v0")).config
    assert (cfg.seed, cfg.policy_iters, cfg.squash, cfg.horizon) == (4, 3, "sat", 10)
    saved = runs.read_preset(run)
    assert saved["name"] == "cartpole-tiny" and saved["seed"] == 4
    assert saved["overrides"] == {"policy_iters": 3, "squash": "sat"}
    with pytest.raises(SystemExit):
        main(["train", "--preset", "cartpole-tiny", "--trials", "0"])
    assert main(["evaluate", str(tmp_path / "nothing")]) == 2  # no preset.json: one line, status 2
    with pytest.raises(FileNotFoundError, match="preset.json"):
        main(["--debug", "evaluate", str(tmp_path / "nothing")])
    with pytest.raises(FileNotFoundError, match="results.json"):
        report([run])


def test_preset_env_kwargs_reach_training_and_evaluation(tmp_path, monkeypatch):
    """A preset's ``env_kwargs`` build the env of training (the agent's cost comes from its spec) and of
    the evaluation."""
    wide = replace(presets.PRESETS["cartpole-tiny"], env_kwargs={"cost_width": 0.5})
    monkeypatch.setitem(presets.PRESETS, "tiny-wide", wide)
    run = tmp_path / "run"
    agent = runs.train("tiny-wide", run, trials=2, progress=False)
    assert agent.spec.cost_width == 0.5
    assert json.loads((run / "preset.json").read_text())["env_kwargs"] == {"cost_width": 0.5}
    seen = []
    original = runs.make_env
    monkeypatch.setattr(runs, "make_env", lambda env_id, **kw: seen.append(kw) or original(env_id, **kw))
    runs.evaluate(run, rollouts=2)
    assert seen == [{"cost_width": 0.5}]
    assert runs.load_agents(run)[0].spec.cost_width == 0.5


def test_evaluate_runs_on_the_runs_thread_count_and_restores_the_callers(tmp_path, monkeypatch):
    """The predicted costs depend on the thread count at rounding level: evaluating a run again must use
    the count it was trained with (the agent's ``threads``), and leave the caller's as it was."""
    import torch

    from spmt_rl.experiments import cartpole

    run = tmp_path / "run"
    runs.train("cartpole-tiny", run, trials=2, progress=False, threads=1)
    seen = []
    original = cartpole.evaluate_cartpole
    monkeypatch.setattr(cartpole, "evaluate_cartpole", lambda *a, **k: seen.append(torch.get_num_threads())
                        or original(*a, **k))
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        runs.evaluate(run, rollouts=2)
        assert seen == [1] and torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_a_run_directory_of_another_preset_seed_or_setting_is_refused(tmp_path, capsys):
    run = tmp_path / "run"
    runs.train("cartpole-tiny", run, trials=1, progress=False, policy_iters=4)
    with pytest.raises(ValueError, match=r"preset 'cartpole-tiny' \(now 'cartpole-tiny-independent'\)"):
        runs.train("cartpole-tiny-independent", run, trials=1, progress=False)
    with pytest.raises(ValueError, match=r"seed 0 \(now 3\)"):
        runs.train("cartpole-tiny", run, trials=1, seed=3, progress=False, policy_iters=4)
    with pytest.raises(ValueError, match=r"policy_iters = 4 \(now 7\)"):
        runs.train("cartpole-tiny", run, trials=1, progress=False, policy_iters=7)
    runs.train("cartpole-tiny", run, trials=2, progress=False)  # no overrides given: the run's own settings
    saved = runs.read_preset(run)
    assert saved["name"] == "cartpole-tiny" and saved["overrides"] == {"policy_iters": 4}
    # the CLI: one line on stderr, exit status 2, no traceback
    assert main(["train", "--preset", "cartpole-tiny-independent", "--run-dir", str(run), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("spmt-rl train: error: ") and "Traceback" not in err and err.count("\n") == 1
    with pytest.raises(ValueError, match="holds a run made with"):
        main(["--debug", "train", "--preset", "cartpole-tiny-independent", "--run-dir", str(run), "--no-progress"])
    with pytest.raises(ValueError, match="unknown preset"):
        runs.train("cartpole-huge", tmp_path / "other", progress=False)


def test_a_run_of_another_explicit_configuration_is_refused(tmp_path):
    """``train(config=...)`` (as a sweep's job calls it) compares the whole experiment with the saved one."""
    from dataclasses import replace

    from spmt_rl.experiments.presets import PRESETS

    run, tiny = tmp_path / "run", PRESETS["cartpole-tiny"]
    runs.train("cartpole-tiny", run, progress=False, config=replace(tiny, trials=1))
    assert runs.read_preset(run)["trials"] == 1
    with pytest.raises(ValueError, match=r"num_basis = 10 \(now 5\)"):
        runs.train("cartpole-tiny", run, progress=False, config=replace(tiny, agent=replace(tiny.agent, num_basis=5)))
    with pytest.raises(ValueError, match=r"env_kwargs = \{\} \(now \{'cost_width': 0.5\}\)"):
        runs.train("cartpole-tiny", run, progress=False, config=replace(tiny, trials=1, env_kwargs={"cost_width": 0.5}))
    agent = runs.train("cartpole-tiny", run, progress=False, config=replace(tiny, trials=1))  # the same: resumes
    assert len(agent.history) == 1


def test_nothing_is_written_for_settings_that_do_not_validate(tmp_path):
    with pytest.raises(ValueError, match="policy_iters"):
        runs.train("cartpole-tiny", tmp_path / "bad", progress=False, policy_iters=0)
    with pytest.raises(ValueError, match="unknown agent settings"):
        runs.train("cartpole-tiny", tmp_path / "bad", progress=False, momentum=0.9)
    assert not (tmp_path / "bad").exists()


def test_cli_independent_controllers_nearest_target(tmp_path):
    """Experiment 3's plumbing: one single-target agent per training target in its own sub-run, each
    resumable, tested with the controller of the nearest training target."""
    run = tmp_path / "exp3"
    argv = ["train", "--preset", "cartpole-tiny-independent", "--run-dir", str(run), "--no-progress"]
    assert main(argv) == 0
    subs = sorted(p.name for p in run.iterdir() if p.is_dir())
    assert subs == ["target+0.50", "target-0.50"]
    env = gym.make("SPMTCartPole-v0")
    for name, tau in (("target-0.50", -0.5), ("target+0.50", 0.5)):
        a = SPMTPILCO.load(run / name / "checkpoint.pt", env)
        assert a.training_targets.tolist() == [[tau]] and len(a.rollouts) == 2
    assert main(["evaluate", str(run), "--rollouts", "2", "--generalisation"]) == 0
    res = json.loads((run / "results.json").read_text())
    assert res["trials"] == 4 and res["training_targets"] == [[-0.5], [0.5]]  # (n, T)
    assert set(json.loads((run / "evaluation.json").read_text())["targets"]) == {"-0.50", "+0.50"}


@pytest.mark.parametrize("seed", [0, 3])
def test_independent_controllers_are_seeded_s_times_n_plus_i(tmp_path, seed):
    """Controller ``i`` of ``n`` in a run with seed ``s`` has seed ``s * n + i``: no two runs share one."""
    run = tmp_path / "run"
    runs.train("cartpole-tiny-independent", run, trials=1, seed=seed, progress=False)
    agents = runs.load_agents(run)
    assert [a.training_targets.tolist() for a in agents] == [[[-0.5]], [[0.5]]]
    assert [a.config.seed for a in agents] == [2 * seed, 2 * seed + 1]
    assert runs.read_preset(run)["seed"] == seed
    from spmt_rl.experiments.results import run_summary

    assert run_summary(run, agents, "cartpole-tiny-independent")["seed"] == seed  # the run's, not controller 0's


def test_a_run_dir_that_is_a_file_is_one_line_with_status_2(tmp_path, capsys):
    (tmp_path / "taken").write_text("not a directory")
    for run in (tmp_path / "taken", tmp_path / "taken" / "below"):
        assert main(["train", "--preset", "cartpole-tiny", "--run-dir", str(run), "--no-progress"]) == 2
        err = capsys.readouterr().err
        assert err == f"spmt-rl train: error: the run directory {run} cannot be made: {tmp_path / 'taken'} is a file\n"


def test_a_presets_evaluation_defaults_yield_to_the_callers(tmp_path, monkeypatch):
    """A preset's own ``rollouts`` is the default of ``evaluate``; a given ``rollouts`` replaces it (it is not
    passed on to the protocol as an option it does not take)."""
    own = replace(presets.PRESETS["cartpole-tiny"], evaluation={"rollouts": 3})
    monkeypatch.setitem(presets.PRESETS, "tiny-own-rollouts", own)
    run = tmp_path / "run"
    runs.train("tiny-own-rollouts", run, trials=2, progress=False)
    assert runs.evaluate(run)["rollouts_per_target"] == 3
    assert runs.evaluate(run, rollouts=2)["rollouts_per_target"] == 2
