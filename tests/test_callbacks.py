"""Callbacks of ``learn``: TensorBoard tags, restart objectives, checkpoints, user callbacks and the
order of the events."""

import pytest

from spmt_rl.agents import AgentConfig
from spmt_rl.agents.callbacks import log_trial
from spmt_rl.agents.checkpoint import read_checkpoint


def test_tensorboard_tags_are_written(learned):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    _, run = learned
    acc = EventAccumulator(str(run), size_guidance={"images": 0, "scalars": 0})
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    for tag in ["rollout/cost_sum", "rollout/predicted_cost_sum", "rollout/target", "model/nll",
                "policy/objective", "policy/lbfgs_iterations", "time/model_fit_s", "time/policy_search_s",
                "targets/utility/0", "model/noise/x", "model/lengthscales/x/sin(theta)",
                "rollout/predicted_cost_sum/target_2"]:  # fmt: skip
        assert tag in tags, tag
    assert "rollout/predicted_vs_incurred" in acc.Tags()["images"]
    assert "config/text_summary" in acc.Tags()["tensors"]
    assert [e.step for e in acc.Scalars("rollout/cost_sum")] == [0, 1, 2]


class Writer:
    def __init__(self):
        self.scalars = {}

    def add_scalar(self, tag, value, step):
        self.scalars[tag] = (value, step)


def test_restart_objectives_are_logged(learned):
    agent, _ = learned
    w = Writer()
    rec = {**agent.history[-1], "policy_restart_objectives": [3.0, 2.5]}
    log_trial(w, agent, rec, None)
    assert w.scalars["policy/restart_objective/0"] == (3.0, rec["trial"])
    assert w.scalars["policy/restart_objective/1"] == (2.5, rec["trial"])
    assert w.scalars["rollout/cost_sum"] == (pytest.approx(rec["cost_sum"]), rec["trial"])


def test_checkpoint_callback_writes_after_every_trial(learned):
    agent, run = learned
    assert len(read_checkpoint(run / "checkpoint.pt", AgentConfig)["rollouts"]) == len(agent.rollouts) == 3


def squeeze_steps(events):
    """``events`` with every run of consecutive ``search_step`` events reduced to one."""
    return [e for i, e in enumerate(events) if not (e == "search_step" and i and events[i - 1] == e)]


def test_user_callbacks_see_every_event_in_order(small_agent, tmp_path):
    """A list of callbacks: each sees every event, in the documented order, after the agent's own
    callbacks (the checkpoint of a trial is on disk when a user callback sees its rollout)."""
    seen = {"a": [], "b": []}
    checkpointed = []

    def recorder(name):
        def cb(agent, event, info):
            seen[name].append(event)
            if event == "rollout" and name == "a":
                checkpointed.append(len(read_checkpoint(tmp_path / "checkpoint.pt", AgentConfig)["rollouts"]))
                assert (agent.last_prediction is None) == (info["kind"] == "random")

        return cb

    small_agent(tmp_path, policy_restarts=1).learn(n_trials=3, callback=[recorder("a"), recorder("b")])
    assert seen["a"] == seen["b"]
    search = ["search_start", "search_step", "search_end"]  # search_step: once per objective evaluation
    policy_trial = ["model_fit", *search, *search, "policy_search", "rollout"]  # one search and one restart
    expected = ["learn_start", "rollout", *policy_trial, *policy_trial, "learn_end"]  # a random trial first
    assert squeeze_steps(seen["a"]) == expected
    assert seen["a"].count("search_step") >= 4
    assert checkpointed == [1, 2, 3]


@pytest.mark.parametrize("stop_at", ["model_fit", "policy_search"])
def test_returning_false_stops_learning_after_that_event(small_agent, stop_at):
    """Stopping at ``model_fit`` or ``policy_search`` ends ``learn`` before the trial's rollout."""
    events = []

    def cb(agent, event, info):
        events.append(event)
        return event != stop_at

    agent = small_agent().learn(n_trials=3, callback=cb)
    assert len(agent.rollouts) == 1 and events[-2:] == [stop_at, "learn_end"]


def test_a_resume_after_a_kill_between_log_and_checkpoint_logs_no_step_twice(small_agent, tmp_path, monkeypatch):
    """The trial after the last checkpoint is redone on resume; what the interrupted run had logged of it is
    purged, so every trial appears once in TensorBoard."""
    import gymnasium as gym
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from spmt_rl.agents import SPMTPILCO, CheckpointCallback

    original = CheckpointCallback.__call__

    def dies_at_trial_2(self, agent, event, info):
        if event == "rollout" and info["trial"] == 2:
            raise KeyboardInterrupt  # killed after TensorBoard got trial 2, before its checkpoint
        return original(self, agent, event, info)

    monkeypatch.setattr(CheckpointCallback, "__call__", dies_at_trial_2)
    with pytest.raises(KeyboardInterrupt):
        small_agent(tmp_path).learn(4)
    monkeypatch.setattr(CheckpointCallback, "__call__", original)
    agent = SPMTPILCO.load(tmp_path / "checkpoint.pt", gym.make("SPMTCartPole-v0"), log_dir=tmp_path, progress=False)
    assert len(agent.history) == 2
    agent.learn(4)
    acc = EventAccumulator(str(tmp_path), size_guidance={"scalars": 0})
    acc.Reload()
    assert [e.step for e in acc.Scalars("rollout/cost_sum")] == [0, 1, 2, 3]
    assert acc.Scalars("rollout/cost_sum")[2].value == pytest.approx(agent.history[2]["cost_sum"])


def test_progress_bars_label_the_restarts_and_report_no_time_left(small_agent, capsys):
    small_agent(progress=True, policy_restarts=1).learn(2)
    err = capsys.readouterr().err
    assert "restart 1/1" in err and "policy search" in err
    assert "elapsed" in err and "last trial" in err and "<" not in err.split("trials:")[-1].split("\n")[0]
