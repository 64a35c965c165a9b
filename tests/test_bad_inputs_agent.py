"""Bad inputs at the agent's, the checkpoints' and the command line's boundary: one table per entry point.

Every row asserts the exception type and that the message names what is wrong.
"""

import zipfile

import gymnasium as gym
import numpy as np
import pytest
import torch

from spmt_rl.agents import SPMTPILCO
from spmt_rl.agents.checkpoint import agent_state, read_state, write_state
from spmt_rl.experiments.cli import main

XI = np.diag([0.01, 0, 0, 0])
NAN_XI = np.full((4, 4), np.nan)

# (settings, exception, message fragment): TypeError for a value of the wrong type (a count that is no
# integer, a number given as a string or a bool), ValueError for one out of range
CONFIG_CASES = [
    (dict(horizon=0), ValueError, "horizon"),
    (dict(horizon=-5), ValueError, "horizon"),
    (dict(horizon=2.7), TypeError, "horizon"),
    (dict(horizon=100), ValueError, "exceeds the env's time limit"),
    (dict(horizon=True), TypeError, "horizon"),
    (dict(num_basis=0), ValueError, "num_basis"),
    (dict(num_basis=-3), ValueError, "num_basis"),
    (dict(policy_iters=0), ValueError, "policy_iters"),
    (dict(policy_iters=-1), ValueError, "policy_iters"),
    (dict(gp_iters=-1), ValueError, "gp_iters"),
    (dict(sparse_threshold=0), ValueError, "sparse_threshold"),
    (dict(num_inducing=0), ValueError, "num_inducing"),
    (dict(random_rollouts=0), ValueError, "random_rollouts"),
    (dict(target_cov=np.full((4, 4), np.inf)), ValueError, "target_cov"),
    (dict(target_cov=NAN_XI), ValueError, "target_cov"),
    (dict(target_cov=np.eye(3)), ValueError, "target_cov"),
    (dict(target_cov=np.triu(np.ones((4, 4)))), ValueError, "target_cov"),
    (dict(target_cov=-np.eye(4)), ValueError, "target_cov"),
    (dict(target_cov="abc"), ValueError, "target_cov"),
    (dict(seed=-1), ValueError, "seed"),
    (dict(seed=1.5), TypeError, "seed"),
    (dict(seed=True), TypeError, "seed"),
    (dict(policy="mlp"), ValueError, "policy"),
    (dict(squash="tanh"), ValueError, "squash"),
    (dict(policy_increment=0.0), ValueError, "policy_increment"),
    (dict(policy_increment=float("inf")), ValueError, "policy_increment"),
    (dict(policy_increment=True), ValueError, "policy_increment"),
    (dict(policy_increment=0.5), ValueError, "command_names"),  # the cart-pole's state holds no command
    (dict(target_selection="best"), ValueError, "target_selection"),
    (dict(target_curriculum=-1), ValueError, "target_curriculum"),
    (dict(target_curriculum=1.5), TypeError, "target_curriculum"),
    (dict(target_curriculum=True), TypeError, "target_curriculum"),
    (dict(target_proposal="auto"), ValueError, "target_proposal"),
    (dict(target_proposal="worst_predicted", proposal_candidates=1), ValueError, "proposal_candidates"),
    (dict(target_proposal="worst_predicted", proposal_candidates=0), ValueError, "proposal_candidates"),
    (dict(target_proposal="worst_predicted", max_training_targets=1), ValueError, "max_training_targets"),
    (dict(max_training_targets=0), ValueError, "max_training_targets"),
    (dict(target_proposal="worst_predicted", proposal_margin=-0.1), ValueError, "proposal_margin"),
    (dict(target_proposal="worst_predicted", proposal_margin=float("inf")), ValueError, "proposal_margin"),
    (dict(target_proposal="worst_predicted", proposal_margin="0.05"), TypeError, "proposal_margin"),
    (dict(target_proposal="worst_predicted", proposal_start_cost=-1.0), ValueError, "proposal_start_cost"),
    (dict(target_proposal="worst_predicted", proposal_start_cost=float("nan")), ValueError, "proposal_start_cost"),
    (dict(policy_restarts=-1), ValueError, "policy_restarts"),
    (dict(restart_noise=-0.1), ValueError, "restart_noise"),
    (dict(restart_noise=float("nan")), ValueError, "restart_noise"),
    (dict(policy_restarts=1.5), TypeError, "policy_restarts"),
    (dict(policy_restarts=True), TypeError, "policy_restarts"),
    (dict(restart_noise="0.1"), TypeError, "restart_noise"),
    (dict(restart_noise=True), TypeError, "restart_noise"),
    (dict(restart_trials=-1), ValueError, "restart_trials"),
    (dict(restart_trials=2.5), TypeError, "restart_trials"),
    (dict(restart_trials=False), TypeError, "restart_trials"),
    (dict(policy_stall_rtol=-1e-4), ValueError, "policy_stall_rtol"),
    (dict(policy_stall_rtol=float("nan")), ValueError, "policy_stall_rtol"),
    (dict(policy_stall_rtol="1e-4"), TypeError, "policy_stall_rtol"),
    (dict(policy_stall_iters=0), ValueError, "policy_stall_iters"),
    (dict(compile="yes"), TypeError, "compile"),
    (dict(compile=1), TypeError, "compile"),
    (dict(training_targets=[]), ValueError, "training_targets"),
    (dict(training_targets=[2.0]), ValueError, r"training_targets\[0\]"),
    (dict(training_targets=[0.0, 1.7]), ValueError, r"training_targets\[1\]"),
    (dict(training_targets=[[0.0, 1.0]]), ValueError, "training_targets"),
    (dict(training_targets=["a"]), TypeError, r"training_targets\[0\]"),
    (dict(training_targets=["0.5"]), TypeError, r"training_targets\[0\]"),
    (dict(training_targets=[True]), TypeError, r"training_targets\[0\]"),
    (dict(training_targets=[float("nan")]), ValueError, "training_targets"),
    (dict(momentum=0.9), TypeError, "momentum"),
]


def make(**kw):
    cfg = dict(training_targets=[-0.5, 0.5], target_cov=XI, horizon=5, num_basis=5, policy_iters=1, gp_iters=5,
               progress=False)  # fmt: skip
    cfg.update(kw)
    return SPMTPILCO(gym.make("SPMTCartPole-v0"), **cfg)


@pytest.mark.parametrize("kw, err, match", CONFIG_CASES)
def test_agent_settings(kw, err, match):
    with pytest.raises(err, match=match):
        make(**kw)


def test_an_env_without_a_goal_spec_is_refused():
    with pytest.raises(TypeError, match="goal_spec"):
        SPMTPILCO(gym.make("CartPole-v1"), [0.0])


@pytest.fixture(scope="module")
def agent():
    return make().learn(2)


@pytest.mark.parametrize("n, err", [(-1, ValueError), (0, ValueError), (2.5, TypeError), ("3", TypeError),
                                    (True, TypeError)])
def test_learn_needs_a_positive_whole_number_of_trials(agent, n, err):
    with pytest.raises(err, match="n_trials"):
        agent.learn(n)


OBS = {"observation": np.zeros(4), "desired_goal": np.array([0.0, 0.6])}
PREDICT_CASES = [
    ({**OBS, "observation": np.array([0.0, np.nan, 0.0, 0.0])}, "state"),
    ({**OBS, "observation": np.array([0.0, np.inf, 0.0, 0.0])}, "state"),
    ({**OBS, "observation": np.zeros(3)}, "state must be"),
    ({**OBS, "desired_goal": np.array([9.0, 0.6])}, "target"),
    ({**OBS, "desired_goal": np.array([np.nan, 0.6])}, "target"),
    ({**OBS, "observation": ["a", "b", "c", "d"]}, "arrays of numbers"),
    ({"observation": np.zeros(4)}, r"missing \['desired_goal'\], given \['observation'\]"),
    ({"desired_goal": np.zeros(2), "achieved_goal": np.zeros(2)},
     r"missing \['observation'\], given \['achieved_goal', 'desired_goal'\]"),
    (np.zeros(4), r"missing \['observation', 'desired_goal'\], given ndarray"),
]


@pytest.mark.parametrize("obs, match", PREDICT_CASES)
def test_predict_refuses_what_would_give_a_silent_nan(agent, obs, match):
    with pytest.raises(ValueError, match=match):
        agent.predict(obs)


def test_act_and_predict_accept_good_single_and_batched_inputs(agent):
    a, _ = agent.predict(OBS)
    b = agent.act(np.zeros((3, 4)), np.zeros((3, 1)))
    assert a.shape == (1,) and b.shape == (3, 1) and np.all(np.isfinite(b))


def test_save_to_a_directory_is_refused_and_leaves_nothing(agent, tmp_path):
    with pytest.raises(ValueError, match="is a directory"):
        agent.save(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == []
    assert not tmp_path.with_name(tmp_path.name + ".tmp").exists()


# ----------------------------------------------------------------------------- checkpoints
def _edit(agent, tmp_path, name, change):
    state = agent_state(agent)
    change(state)
    write_state(state, tmp_path / name)
    return tmp_path / name


def _policy_nan(s):
    s["policy"]["targets"] = s["policy"]["targets"] * np.nan


def _policy_shape(s):
    s["policy"]["targets"] = torch.zeros(7, 1, dtype=torch.float64)


def _rollout_shape(s):
    s["rollouts"][0]["states"] = torch.zeros(5, 3, dtype=torch.float64)


def _rng(s):
    s["torch_rng"] = torch.zeros(10, dtype=torch.uint8)


CHECKPOINT_CASES = [
    ("horizon", lambda s: s["config"].update(horizon=-3), "horizon"),
    ("version", lambda s: s.update(package_version="99.0"), "newer"),
    ("nan policy", _policy_nan, "policy"),
    ("policy shape", _policy_shape, "policy"),
    ("rollout shape", _rollout_shape, "rollout 0"),
    ("no rollouts", lambda s: s.pop("rollouts"), "rollouts"),
    ("no model", lambda s: s.pop("model"), "model"),
    ("rng", _rng, "random generator"),
    ("unknown setting", lambda s: s["config"].update(momentum=0.9), "momentum"),
    ("other env", lambda s: s.update(spec_state_names=["a", "b", "c", "d"]), "states"),
]


@pytest.mark.parametrize("name, change, match", CHECKPOINT_CASES, ids=[c[0] for c in CHECKPOINT_CASES])
def test_checkpoints_that_do_not_validate(agent, tmp_path, name, change, match):
    path = _edit(agent, tmp_path, "bad.pt", change)
    with pytest.raises(ValueError, match=match):
        SPMTPILCO.load(path, gym.make("SPMTCartPole-v0"))


def _flip_every_record(path, out_dir):
    """One copy of ``path`` per zip record, with one byte flipped in the middle of that record's data."""
    data = path.read_bytes()
    with zipfile.ZipFile(path) as z:
        infos = [i for i in z.infolist() if i.file_size > 0]
    copies = []
    for i, info in enumerate(infos):
        name_len, extra_len = int.from_bytes(data[info.header_offset + 26: info.header_offset + 28], "little"), \
            int.from_bytes(data[info.header_offset + 28: info.header_offset + 30], "little")  # fmt: skip
        start = info.header_offset + 30 + name_len + extra_len
        pos = start + info.compress_size // 2
        flipped = bytearray(data)
        flipped[pos] ^= 0xFF
        copies.append(out_dir / f"flip{i}.pt")
        copies[-1].write_bytes(bytes(flipped))
    return infos, copies


@pytest.mark.parametrize("legacy", [False, True], ids=["sealed", "plain format 1"])
def test_a_byte_flipped_inside_any_record_is_caught(agent, tmp_path, legacy):
    path = tmp_path / "agent.pt"
    if legacy:  # the tracked runs' format: no digest, so the zip CRCs are what catches a flip
        torch.save({**agent_state(agent), "format": 1}, path)
    else:
        agent.save(path)
    assert read_state(path)["config"]["horizon"] == 5
    infos, copies = _flip_every_record(path, tmp_path)
    assert len(copies) == len(infos) >= (2 if not legacy else 10)
    for copy in copies:
        with pytest.raises(ValueError, match="corrupt|cannot read"):
            SPMTPILCO.load(copy, gym.make("SPMTCartPole-v0"))


def test_truncated_missing_and_foreign_files(agent, tmp_path):
    agent.save(tmp_path / "agent.pt")
    data = (tmp_path / "agent.pt").read_bytes()
    (tmp_path / "cut.pt").write_bytes(data[: len(data) // 2])
    torch.save({"format": 99}, tmp_path / "future.pt")
    for name, match in (("cut.pt", "cannot read"), ("missing.pt", "cannot read"), ("future.pt", "format")):
        with pytest.raises(ValueError, match=match):
            SPMTPILCO.load(tmp_path / name, gym.make("SPMTCartPole-v0"))


def test_a_corrupt_checkpoint_points_to_the_previous_one(small_agent, tmp_path):
    agent = small_agent(tmp_path).learn(3)
    prev = tmp_path / "checkpoint.prev.pt"
    assert len(SPMTPILCO.load(prev, agent.env).rollouts) == 2  # the one before the last trial
    data = bytearray((tmp_path / "checkpoint.pt").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (tmp_path / "checkpoint.pt").write_bytes(bytes(data))
    with pytest.raises(ValueError, match="checkpoint.prev.pt, is kept: copy it over"):
        SPMTPILCO.load(tmp_path / "checkpoint.pt", agent.env)


# ----------------------------------------------------------------------------- command line
CLI_CASES = [
    (["train", "--preset", "cartpole-tiny", "--trials", "-1"], "--trials"),
    (["train", "--preset", "cartpole-tiny", "--trials", "0"], "--trials"),
    (["train", "--preset", "cartpole-tiny", "--threads", "0"], "--threads"),
    (["train", "--preset", "cartpole-tiny", "--seed", "-1"], "--seed"),
    (["train", "--preset", "cartpole-tiny", "--policy-iters", "0"], "--policy-iters"),
    (["train", "--preset", "cartpole-tiny", "--policy-restarts", "-1"], "--policy-restarts"),
    (["train", "--preset", "cartpole-tiny", "--trials", "two"], "--trials"),
    (["train", "--preset", "cartpole-huge"], "--preset"),
    (["train", "--preset", "cartpole-tiny", "--squash", "tanh"], "--squash"),
    (["evaluate", "x", "--rollouts", "0"], "--rollouts"),
]


@pytest.mark.parametrize("argv, match", CLI_CASES)
def test_command_line_arguments(argv, match, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2 and match in capsys.readouterr().err


def test_command_line_user_errors_are_one_line(tmp_path, capsys):
    assert main(["evaluate", str(tmp_path / "nothing")]) == 2
    assert main(["report", str(tmp_path / "nothing")]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 2 and "preset.json" in err[0] and "results.json" in err[1]


def test_an_arm_target_that_is_no_tower_goal_fails_when_the_agent_is_made():
    env = gym.make("SPMTLynxArm-v0")
    try:
        with pytest.raises(ValueError, match=r"training_targets\[1\]"):
            SPMTPILCO(env, [[0.15, -0.06, 0.0645], [0.15, -0.06, 0.05]], policy="affine", progress=False)
    finally:
        env.close()
