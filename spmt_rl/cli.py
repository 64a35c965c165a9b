"""``spmt-rl`` command line: train a preset, evaluate a run.

    spmt-rl train --preset cartpole-exp1 [--trials N] [--seed S] [--run-dir DIR]
    spmt-rl evaluate RUN_DIR [--rollouts N]

Only this module parses arguments; the library takes plain arguments (typed preset dataclasses).
A run directory holds ``checkpoint.pt`` (written after every trial), TensorBoard event files and,
after ``evaluate``, ``evaluation.json``. ``train`` on an existing run directory resumes it.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from spmt_rl.arm_experiment import TEST_BLOCKS, TRAIN_BLOCKS, block_goal
from spmt_rl.envs.lynx_kinematics import BLOCK_SIZE as _B

__all__ = ["PRESETS", "Preset", "evaluate", "main", "train"]

log = logging.getLogger("spmt_rl")


@dataclass(frozen=True)
class Preset:
    """A named experiment configuration (paper section 5.1 unless stated)."""

    env_id: str
    training_targets: tuple  # scalars (1-D targets) or tuples
    target_cov_diag: tuple[float, ...]
    trials: int
    policy: str = "rbf"
    horizon: int = 40
    agent_kwargs: dict = field(default_factory=dict)


PRESETS: dict[str, Preset] = {
    # 150 L-BFGS iterations per policy search, as PILCO's cart-pole (opt.length = 150): with 50, two of
    # four seeds stalled or stayed brittle within 15 trials
    "cartpole-single": Preset(
        "SPMTCartPole-v0", (0.0,), (0.0, 0.0, 0.0, 0.0), trials=15, agent_kwargs={"policy_iters": 150}
    ),
    "cartpole-exp1": Preset("SPMTCartPole-v0", (-1.0, -0.5, 0.0, 0.5, 1.0), (0.1**2, 0.0, 0.0, 0.0), trials=20),
    "cartpole-exp2": Preset("SPMTCartPole-v0", (-1.0, -0.5, 0.0, 0.5, 1.0), (0.0, 0.0, 0.0, 0.0), trials=20),
    # paper section 5.2: blocks 2, 4, 5 as training targets, Xi = b^2/4 I, 16 trials of 5 s, affine, theta = 0;
    # 150 L-BFGS iterations (with 50 the final distances were 1.1-3.1 cm instead of 1.2-2.5 cm, seed 0)
    "arm-stack": Preset(
        "SPMTLynxArm-v0", tuple(block_goal(j) for j in TRAIN_BLOCKS), (_B**2 / 4,) * 3, trials=16,
        policy="affine", horizon=10, agent_kwargs={"policy_iters": 150},
    ),
    # the baseline: one independently trained affine controller per block, 10 trials each (paper: 50 in all)
    **{
        f"arm-block{j}": Preset("SPMTLynxArm-v0", (block_goal(j),), (0.0,) * 3, trials=10, policy="affine",
                                horizon=10, agent_kwargs={"policy_iters": 150})
        for j in TEST_BLOCKS
    },
    "cartpole-tiny": Preset(
        "SPMTCartPole-v0", (-0.5, 0.5), (0.0, 0.0, 0.0, 0.0), trials=3, horizon=10,
        agent_kwargs={"num_basis": 10, "policy_iters": 5, "gp_iters": 30},
    ),  # fmt: skip
}


def _make_env(env_id: str, **kwargs):
    import gymnasium as gym

    import spmt_rl  # noqa: F401  (registers the environments)

    return gym.make(env_id, **kwargs)


def train(preset: str, run_dir: Path, trials: int | None = None, seed: int = 0, progress: bool = True,
          **overrides):
    """Train (or resume) a preset in ``run_dir``; returns the agent. ``overrides``: :class:`AgentConfig`
    fields that replace the preset's (new runs only; a resumed run keeps its saved configuration)."""
    from spmt_rl.agents.spmt_pilco import SPMTPILCO

    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose one of {sorted(PRESETS)}")
    p = PRESETS[preset]
    env = _make_env(p.env_id)
    ckpt = run_dir / "checkpoint.pt"
    if ckpt.exists():
        log.info("resuming %s", ckpt)
        agent = SPMTPILCO.load(ckpt, env, log_dir=run_dir, progress=progress)
    else:
        agent = SPMTPILCO(
            env, list(p.training_targets), np.diag(p.target_cov_diag), policy=p.policy, horizon=p.horizon,
            seed=seed, log_dir=run_dir, progress=progress, **{**p.agent_kwargs, **overrides},
        )  # fmt: skip
        run_dir.mkdir(parents=True, exist_ok=True)
        info = {"name": preset, **asdict(replace(p)), "overrides": overrides}
        (run_dir / "preset.json").write_text(json.dumps(info, indent=2))
    return agent.learn(trials or p.trials)


def evaluate(run_dir: Path, rollouts: int = 10, seed: int = 12345) -> dict:
    """Roll the run's policy out ``rollouts`` times at each training target; write ``evaluation.json``."""
    from spmt_rl.agents.spmt_pilco import SPMTPILCO

    ckpt = run_dir / "checkpoint.pt"
    if not ckpt.exists():
        raise FileNotFoundError(f"no checkpoint.pt in {run_dir}")
    preset = json.loads((run_dir / "preset.json").read_text())
    if preset["env_id"] == "SPMTLynxArm-v0":
        from spmt_rl.arm_experiment import evaluate_arm

        return evaluate_arm(run_dir, rollouts, seed)
    env = _make_env(preset["env_id"])
    agent = SPMTPILCO.load(ckpt, env, progress=False)
    results = {}
    rng = np.random.default_rng(seed)
    last = max(1, int(round(2.0 / agent.spec.dt)))  # the last 2 s
    for tau in agent.training_targets:
        costs, tail = [], []
        for _ in range(rollouts):
            obs, _ = env.reset(seed=int(rng.integers(2**31 - 1)), options={"target": float(tau[0])})
            c = []
            for _ in range(agent.config.horizon):
                action, _ = agent.predict(obs)
                obs, _, term, trunc, info = env.step(action)
                c.append(info["cost"])
                if term or trunc:
                    break
            costs.append(np.mean(c))
            tail.append(np.mean(c[-last:]))
        costs, tail = np.array(costs), np.array(tail)
        results[f"{tau[0]:+.2f}"] = {
            "mean_cost_per_step": float(costs.mean()),
            "stderr95": float(1.96 * costs.std(ddof=1) / np.sqrt(len(costs))) if len(costs) > 1 else None,
            "mean_cost_per_step_last_2s": float(tail.mean()),
        }
    out = {"run_dir": str(run_dir), "rollouts_per_target": rollouts, "targets": results}
    (run_dir / "evaluation.json").write_text(json.dumps(out, indent=2))
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="spmt-rl", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    t = sub.add_parser("train", help="train (or resume) a preset")
    t.add_argument("--preset", required=True, choices=sorted(PRESETS))
    t.add_argument("--trials", type=int, default=None, help="total trials (default: the preset's)")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--run-dir", type=Path, default=None, help="default: runs/<preset>-seed<S>")
    t.add_argument("--no-progress", action="store_true")
    t.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    t.add_argument("--policy-iters", type=int, default=None, help="override the preset's L-BFGS iterations")
    e = sub.add_parser("evaluate", help="evaluate a run's policy at its training targets")
    e.add_argument("run_dir", type=Path)
    e.add_argument("--rollouts", type=int, default=10)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    if args.command == "train":
        if args.threads:
            import torch

            torch.set_num_threads(args.threads)
        run_dir = args.run_dir or Path("runs") / f"{args.preset}-seed{args.seed}"
        overrides = {} if args.policy_iters is None else {"policy_iters": args.policy_iters}
        agent = train(args.preset, run_dir, args.trials, args.seed, progress=not args.no_progress, **overrides)
        last = agent.history[-1]
        log.info("done: %d trials, last cost sum %.3f", len(agent.history), last["cost_sum"])
        log.info("logs and checkpoint in %s (tensorboard --logdir %s)", run_dir, run_dir)
    else:
        out = evaluate(args.run_dir, args.rollouts)
        for tau, r in out.get("targets", {}).items():
            log.info(
                "target %s: mean cost per step %.4f ± %s (95%%), last 2 s %.4f",
                tau, r["mean_cost_per_step"], r["stderr95"], r["mean_cost_per_step_last_2s"],
            )  # fmt: skip
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
