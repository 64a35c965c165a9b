"""Checkpoints: a save/load round trip, an interrupted ``learn`` that resumes exactly, corrupt files."""

import errno
import os
import signal
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch

from spmt_rl.agents import SPMTPILCO, AgentConfig, checkpoint
from spmt_rl.agents.checkpoint import (
    CHECKPOINT_FORMAT,
    LOCK_NAME,
    RunDirectoryInUse,
    agent_state,
    hold_run_dir,
    read_checkpoint,
    read_state,
    write_state,
)


def test_save_load_round_trip_gives_identical_predictions(learned, tmp_path):
    agent, _ = learned
    agent.save(tmp_path / "agent.pt")
    env = gym.make("SPMTCartPole-v0")
    loaded = SPMTPILCO.load(tmp_path / "agent.pt", env, progress=False)
    obs, _ = env.reset(seed=3, options={"target": 0.3})
    np.testing.assert_array_equal(agent.predict(obs)[0], loaded.predict(obs)[0])
    a, b = agent.predict_trajectory([0.3, -1.0]), loaded.predict_trajectory([0.3, -1.0])
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    assert loaded.config == agent.config and loaded.history == agent.history


def test_checkpoint_holds_plain_data_of_its_format(learned, tmp_path):
    """The file loads with ``weights_only=True``: a SHA-256-sealed payload that carries the format, the config
    and every rollout."""
    import hashlib

    agent, _ = learned
    agent.save(tmp_path / "agent.pt")
    sealed = torch.load(tmp_path / "agent.pt", weights_only=True)
    assert sealed["format"] == CHECKPOINT_FORMAT == 2 and set(sealed) == {"format", "sha256", "payload"}
    assert hashlib.sha256(sealed["payload"].numpy().tobytes()).hexdigest() == sealed["sha256"]
    raw = read_state(tmp_path / "agent.pt")
    assert raw["format"] == CHECKPOINT_FORMAT == agent_state(agent)["format"]
    assert raw["spec_state_names"] == ["x", "x_dot", "theta_dot", "theta"]
    assert len(raw["rollouts"]) == 3 and raw["config"]["horizon"] == 8
    state = read_checkpoint(tmp_path / "agent.pt", AgentConfig)
    assert state["config"] == agent.config
    assert not (tmp_path / "agent.pt.tmp").exists()  # written atomically: the temporary file is renamed


def test_checkpoint_keeps_the_squash(tmp_path):
    env = gym.make("SPMTCartPole-v0")
    agent = SPMTPILCO(env, [0.0], policy="affine", horizon=5, squash="sat", progress=False)
    agent.save(tmp_path / "a.pt")
    assert SPMTPILCO.load(tmp_path / "a.pt", env).policy.squash == "sat"


def test_interrupted_learn_resumes_exactly(small_agent, tmp_path):
    full = small_agent(tmp_path / "full").learn(n_trials=3)
    stop_after = lambda agent, event, info: not (event == "rollout" and info["trial"] == 1)  # noqa: E731
    small_agent(tmp_path / "cut").learn(n_trials=3, callback=stop_after)
    resumed = SPMTPILCO.load(tmp_path / "cut" / "checkpoint.pt", gym.make("SPMTCartPole-v0"),
                             log_dir=tmp_path / "cut", progress=False)  # fmt: skip
    assert len(resumed.rollouts) == 2
    resumed.learn(n_trials=3)
    for r1, r2 in zip(full.rollouts, resumed.rollouts, strict=True):
        for k in r1:
            np.testing.assert_array_equal(r1[k], r2[k])


@pytest.mark.parametrize("event", [pytest.param("model_fit", marks=pytest.mark.slow), "search_step",
                                   pytest.param("policy_search", marks=pytest.mark.slow)])  # fmt: skip
def test_a_learn_killed_inside_a_trial_resumes_exactly(small_agent, tmp_path, event):
    """Killed during trial 2 (after its model fit, in the middle of its search, or after the search), the run
    resumes from the checkpoint of trial 1 and ends as the uninterrupted run does, policy and generators
    included; the previous checkpoint is kept beside it."""
    full = small_agent(tmp_path / "full", policy_restarts=1).learn(n_trials=4)

    def killer(agent, ev, info):
        if ev == event and len(agent.history) == 2 and (ev != "search_step" or info["iteration"] >= 1):
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        small_agent(tmp_path / "cut", policy_restarts=1).learn(n_trials=4, callback=killer)
    assert (tmp_path / "cut" / "checkpoint.prev.pt").exists()
    resumed = SPMTPILCO.load(tmp_path / "cut" / "checkpoint.pt", gym.make("SPMTCartPole-v0"),
                             log_dir=tmp_path / "cut", progress=False).learn(n_trials=4)  # fmt: skip
    for r1, r2 in zip(full.rollouts, resumed.rollouts, strict=True):
        for k in r1:
            np.testing.assert_array_equal(r1[k], r2[k])
    for p1, p2 in zip(full.policy.parameters(), resumed.policy.parameters(), strict=True):
        assert torch.equal(p1, p2)
    assert torch.equal(full.generator.get_state(), resumed.generator.get_state())
    assert full.np_rng.bit_generator.state == resumed.np_rng.bit_generator.state


def test_corrupt_checkpoint_raises(tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="cannot read checkpoint"):
        SPMTPILCO.load(bad, gym.make("SPMTCartPole-v0"))
    torch.save({"format": 99}, tmp_path / "old.pt")
    with pytest.raises(ValueError, match="format"):
        SPMTPILCO.load(tmp_path / "old.pt", gym.make("SPMTCartPole-v0"))


def test_incomplete_or_foreign_checkpoints_raise(learned, tmp_path):
    agent, _ = learned
    state = agent_state(agent)
    write_state({k: v for k, v in state.items() if k != "policy"}, tmp_path / "short.pt")
    with pytest.raises(ValueError, match=r"lacks \['policy'\]"):
        SPMTPILCO.load(tmp_path / "short.pt", gym.make("SPMTCartPole-v0"))
    write_state({**state, "config": {**state["config"], "momentum": 0.9}}, tmp_path / "newer.pt")
    with pytest.raises(ValueError, match="momentum"):
        SPMTPILCO.load(tmp_path / "newer.pt", gym.make("SPMTCartPole-v0"))
    write_state({**state, "spec_state_names": ["a", "b", "c", "d"]}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="checkpoint is for states"):
        SPMTPILCO.load(tmp_path / "other.pt", gym.make("SPMTCartPole-v0"))
    agent.save(tmp_path / "ok.pt")
    with pytest.raises(ValueError, match="needs the env"):
        SPMTPILCO.load(tmp_path / "ok.pt")


def test_a_run_directory_learned_in_by_another_process_is_refused(small_agent, tmp_path):
    """Two learners in one run directory would overwrite each other's checkpoints: the second is refused,
    names the holder and writes nothing; once the holder is gone (killed, too) the directory is free."""
    run = tmp_path / "run"
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys; from spmt_rl.agents.checkpoint import hold_run_dir\n"
         f"with hold_run_dir({str(run)!r}):\n    print('held', flush=True); sys.stdin.read()"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline() == "held\n"
        with pytest.raises(RunDirectoryInUse, match=rf"in use by pid {holder.pid} on .*another log_dir"):
            small_agent(run).learn(n_trials=1)
        assert sorted(p.name for p in run.iterdir()) == [LOCK_NAME]  # no events, no checkpoint
    finally:
        os.kill(holder.pid, signal.SIGKILL)  # a killed holder leaves no stale lock
        holder.wait()
    agent = small_agent(run).learn(n_trials=1)
    assert len(agent.rollouts) == 1 and (run / "checkpoint.pt").exists()
    assert (run / LOCK_NAME).read_text() == ""  # released: nobody named


def test_learn_releases_its_run_directory_however_it_ends(small_agent, tmp_path):
    def fail(agent, event, info):
        if event == "rollout":
            raise KeyError("callback failed")

    with pytest.raises(KeyError, match="callback failed"):
        small_agent(tmp_path).learn(n_trials=1, callback=fail)
    with hold_run_dir(tmp_path):  # free again in this process
        pass
    small_agent(tmp_path).learn(n_trials=1)
    small_agent(None).learn(n_trials=1)  # no run directory: nothing to hold


def test_a_file_system_without_locks_warns_and_learns(small_agent, tmp_path, monkeypatch):
    def no_locks(fd, op):
        raise OSError(errno.ENOLCK, "No locks available")

    monkeypatch.setattr(checkpoint.fcntl, "flock", no_locks)
    with pytest.warns(RuntimeWarning, match=r"could not lock run directory .*No locks available"):
        agent = small_agent(tmp_path).learn(n_trials=1)
    assert len(agent.rollouts) == 1 and (tmp_path / "checkpoint.pt").exists()


def test_a_write_that_fails_on_a_full_disk_leaves_the_checkpoint_and_nothing_else(tmp_path, monkeypatch):
    path = tmp_path / "checkpoint.pt"
    write_state({"a": 1}, path)
    write_state({"a": 2}, path)  # now checkpoint.pt (2) and checkpoint.prev.pt (1)
    before = sorted(p.name for p in tmp_path.iterdir())

    def full_disk(src, dst):
        with open(dst, "wb") as f:  # a half-written copy, then the disk is full
            f.write(b"half")
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(checkpoint.shutil, "copyfile", full_disk)
    with pytest.raises(OSError, match="No space left"):
        write_state({"a": 3}, path)
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # no checkpoint.pt.prev.tmp, no checkpoint.pt.tmp
    assert read_state(path) == {"a": 2}
