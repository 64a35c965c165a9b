"""``spmt-rl`` command line: train a preset, evaluate a run.

    spmt-rl train --preset cartpole-exp1 [--trials N] [--seed S] [--run-dir DIR]
    spmt-rl evaluate RUN_DIR [--rollouts N] [--generalisation]
    spmt-rl report RUN_DIR...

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
    #: one single-target agent per training target (paper's Experiment 3), ``trials`` each, tested with
    #: the controller of the nearest training target
    independent: bool = False
    #: keyword arguments of ``gym.make`` (training and evaluation)
    env_kwargs: dict = field(default_factory=dict)


PRESETS: dict[str, Preset] = {
    # 150 L-BFGS iterations per policy search, as PILCO's cart-pole (opt.length = 150): with 50, two of
    # four seeds stalled or stayed brittle within 15 trials
    # one restart per search: without, seeds 1-3 of 5 settled in a slow swing-up (0.30 per step); with it,
    # seeds 1 and 2 found the fast one at trial 2 (0.19 per step)
    "cartpole-single": Preset(
        "SPMTCartPole-v0", (0.0,), (0.0, 0.0, 0.0, 0.0), trials=15,
        agent_kwargs={"policy_iters": 150, "policy_restarts": 1},
    ),
    # 150 iterations here too: with 50 (seed 0, 17 trials) the policy was uneven across targets, 0.26-0.41 per
    # step at the training targets and up to 0.92 at the unseen +0.3 m; with 150 0.34-0.37 and at most 0.37
    # and one restart per search: without, the policy stayed on a slow swing-up (0.32-0.37 per step at the
    # training targets after 20 trials); with it, seeds 0 and 1 at 17 trials (68 s) cost 0.20-0.24 per step at
    # every training target over 100 test rollouts (README, five targets)
    "cartpole-exp1": Preset("SPMTCartPole-v0", (-1.0, -0.5, 0.0, 0.5, 1.0), (0.1**2, 0.0, 0.0, 0.0), trials=20,
                            agent_kwargs={"policy_iters": 150, "policy_restarts": 1}),
    "cartpole-exp2": Preset("SPMTCartPole-v0", (-1.0, -0.5, 0.0, 0.5, 1.0), (0.0, 0.0, 0.0, 0.0), trials=20,
                            agent_kwargs={"policy_iters": 150, "policy_restarts": 1}),
    # five independent single-target controllers, 10 trials each (the single-target search settings)
    "cartpole-exp3": Preset(
        "SPMTCartPole-v0", (-1.0, -0.5, 0.0, 0.5, 1.0), (0.0, 0.0, 0.0, 0.0), trials=10,
        agent_kwargs={"policy_iters": 150, "policy_restarts": 1}, independent=True,
    ),
    # paper section 5.2: blocks 2, 4, 5 as training targets, Xi = b^2/4 I, 16 trials of 5 s, affine, theta = 0;
    # 150 L-BFGS iterations (with 50 the final distances were 1.1-3.1 cm instead of 1.2-2.5 cm, seed 0)
    "arm-stack": Preset(
        "SPMTLynxArm-v0", tuple(block_goal(j) for j in TRAIN_BLOCKS), (_B**2 / 4,) * 3, trials=16,
        policy="affine", horizon=10, agent_kwargs={"policy_iters": 150},
    ),
    # the same with a cost width of b instead of 2 b, tried for more precise fixed points at the training
    # blocks; it did not help (seed 0: 1.0, 1.4, 1.8, 2.4, 4.3 cm at blocks 2-6; README, block stacking)
    "arm-stack-narrow": Preset(
        "SPMTLynxArm-v0", tuple(block_goal(j) for j in TRAIN_BLOCKS), (_B**2 / 4,) * 3, trials=16,
        policy="affine", horizon=10, agent_kwargs={"policy_iters": 150}, env_kwargs={"cost_width": _B},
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
    ),
    "cartpole-tiny-independent": Preset(
        "SPMTCartPole-v0", (-0.5, 0.5), (0.0, 0.0, 0.0, 0.0), trials=2, horizon=10,
        agent_kwargs={"num_basis": 10, "policy_iters": 5, "gp_iters": 30}, independent=True,
    ),  # fmt: skip
}


def _make_env(env_id: str, **kwargs):
    import gymnasium as gym

    import spmt_rl  # noqa: F401  (registers the environments)

    return gym.make(env_id, **kwargs)


def train(preset: str, run_dir: Path, trials: int | None = None, seed: int = 0, progress: bool = True,
          **overrides):
    """Train (or resume) a preset in ``run_dir``; returns the agent (the last one for ``independent`` presets,
    whose agents live in ``run_dir/target<tau>``). ``overrides``: :class:`AgentConfig` fields that replace the
    preset's (new runs only; a resumed run keeps its saved configuration)."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose one of {sorted(PRESETS)}")
    p = PRESETS[preset]
    run_dir.mkdir(parents=True, exist_ok=True)
    info = {"name": preset, **asdict(replace(p)), "overrides": overrides}
    if not (run_dir / "preset.json").exists():
        (run_dir / "preset.json").write_text(json.dumps(info, indent=2))
    if not p.independent:
        return _train_one(p, run_dir, list(p.training_targets), trials or p.trials, seed, progress, overrides)
    agent = None
    for i, tau in enumerate(p.training_targets):
        sub = _sub_run(run_dir, tau)
        log.info("independent controller %d/%d: target %s in %s", i + 1, len(p.training_targets), tau, sub)
        agent = _train_one(p, sub, [tau], trials or p.trials, seed + i, progress, overrides)
    return agent


def _sub_run(run_dir: Path, tau) -> Path:
    return run_dir / f"target{float(np.asarray(tau).reshape(-1)[0]):+.2f}"


def _train_one(p: Preset, run_dir: Path, targets: list, trials: int, seed: int, progress: bool, overrides: dict):
    from spmt_rl.agents.spmt_pilco import SPMTPILCO

    env = _make_env(p.env_id, **p.env_kwargs)
    ckpt = run_dir / "checkpoint.pt"
    if ckpt.exists():
        log.info("resuming %s", ckpt)
        agent = SPMTPILCO.load(ckpt, env, log_dir=run_dir, progress=progress)
    else:
        agent = SPMTPILCO(
            env, targets, np.diag(p.target_cov_diag), policy=p.policy, horizon=p.horizon,
            seed=seed, log_dir=run_dir, progress=progress, **{**p.agent_kwargs, **overrides},
        )  # fmt: skip
    return agent.learn(trials)


def _load_agents(run_dir: Path, preset: dict, env) -> list:
    from spmt_rl.agents.spmt_pilco import SPMTPILCO

    dirs = [_sub_run(run_dir, t) for t in preset["training_targets"]] if preset.get("independent") else [run_dir]
    for d in dirs:
        if not (d / "checkpoint.pt").exists():
            raise FileNotFoundError(f"no checkpoint.pt in {d}")
    return [SPMTPILCO.load(d / "checkpoint.pt", env, progress=False) for d in dirs]


def evaluate(run_dir: Path, rollouts: int = 10, seed: int = 12345, generalisation: bool = False,
             generalisation_rollouts: int = 100) -> dict:
    """Roll the run's policy out ``rollouts`` times at each training target; write ``evaluation.json``.

    For the cart-pole with ``generalisation``, also the paper's protocol (section 5.1): 100 rollouts at
    each test target -1.5, -1.4, ..., 1.5 m, written with the Figure 3/4 analogs and a filmstrip at an
    unseen target to ``results.json``, ``figures/`` and TensorBoard (``eval/...``). The arm has its
    own protocol (:func:`spmt_rl.arm_experiment.evaluate_arm`).
    """
    if not (run_dir / "preset.json").exists():
        raise FileNotFoundError(f"no preset.json in {run_dir} (not a run directory of `spmt-rl train`)")
    preset = json.loads((run_dir / "preset.json").read_text())
    env = _make_env(preset["env_id"], **preset.get("env_kwargs", {}))
    if preset["env_id"] == "SPMTLynxArm-v0":
        from spmt_rl.arm_experiment import evaluate_arm

        return evaluate_arm(run_dir, rollouts, seed, env=env)
    from spmt_rl.cartpole_experiment import agent_policy, evaluate_generalisation, nearest_controller_policy

    agents = _load_agents(run_dir, preset, env)
    policy = nearest_controller_policy(agents) if preset.get("independent") else agent_policy(agents[0])
    agent = agents[0]
    H = agent.config.horizon
    last = max(1, int(round(2.0 / agent.spec.dt)))  # the last 2 s
    taus = np.concatenate([a.training_targets[:, 0] for a in agents])
    kw = preset.get("env_kwargs") or None
    at = evaluate_generalisation(policy, taus, rollouts, H, seed, last_steps=last, env_kwargs=kw)  # same reduction
    results = {
        f"{tau:+.2f}": {
            "mean_cost_per_step": m, "stderr95": se if rollouts > 1 else None, "mean_cost_per_step_last_2s": tail,
            "swing_up_s": up,
        }
        for tau, m, se, tail, up in zip(taus, at["mean_cost_per_step"], at["stderr95"], at["mean_cost_last_2s"],
                                        at["swing_up_s"], strict=True)
    }  # fmt: skip
    out = {"run_dir": str(run_dir), "rollouts_per_target": rollouts, "seed": seed, "targets": results}
    (run_dir / "evaluation.json").write_text(json.dumps(out, indent=2))
    if generalisation:
        out["generalisation"] = _generalisation(run_dir, agents, policy, preset, generalisation_rollouts, seed)
    return out


def _generalisation(run_dir: Path, agents: list, policy, preset: dict, rollouts: int, seed: int) -> dict:
    """The paper's test protocol for one cart-pole run (one SPMT agent, or the independent controllers);
    writes results.json and figures/."""
    from spmt_rl.cartpole_experiment import (
        TEST_TARGETS,
        evaluate_generalisation,
        figure3,
        figure4,
        filmstrip,
        rollout_costs,
        target_masks,
    )

    agent = agents[0]
    H = agent.config.horizon
    taus = np.concatenate([a.training_targets[:, 0] for a in agents])
    kw = preset.get("env_kwargs") or None
    gen = evaluate_generalisation(policy, TEST_TARGETS, rollouts, H, seed, env_kwargs=kw)
    tt = np.asarray(gen["targets"])
    cost = np.asarray(gen["mean_cost_per_step"])
    covered, between = target_masks(tt, taus)
    near = agents[int(np.argmin(np.abs(taus + 0.5)))] if len(agents) > 1 else agent  # Exp. 3: the -0.5 controller
    pred = near.predict_trajectory(-0.5)
    incurred = rollout_costs(policy, [-0.5], rollouts, H, seed + 10**6, kw)[0]  # (R, H)
    xi = np.asarray(agent.config.target_cov)
    sd = float(np.sqrt(xi[0, 0])) if xi[0, 0] > 0 else None
    hist = [h for a in agents for h in a.history]
    res = {
        "name": run_dir.name, "preset": preset["name"], "seed": agent.config.seed,
        "config": {k: v for k, v in asdict(agent.config).items() if k not in ("seed", "training_targets")},
        "trials": sum(len(a.rollouts) for a in agents),
        "experience_s": float(sum(len(r["states"]) for a in agents for r in a.rollouts) * agent.spec.dt),
        "training_targets": taus.tolist(), "target_cov": agent.config.target_cov,
        "expected_at_-0.5": float(pred["cost_mean"][0].mean()), "incurred_at_-0.5": float(incurred.mean()),
        "mean_cost_covered": float(cost[covered].mean()), "mean_cost_between": float(cost[between].mean()),
        "max_cost_covered": float(cost[covered].max()),
        "wall_time_s": {k: float(sum(h.get(f"{k}_s", 0.0) for h in hist)) for k in ("model_fit", "policy_search",
                                                                                     "rollout")},
        "generalisation": gen,
    }  # fmt: skip
    figs = run_dir / "figures"
    figs.mkdir(parents=True, exist_ok=True)
    f3 = figure3(gen, taus, target_sd=sd, title=f"{res['name']}\ncost per step at the test targets")
    f4 = figure4(pred["cost_mean"][0], pred["cost_var"][0], incurred, agent.spec.dt,
                 title=f"{res['name']}\npredicted vs incurred cost at tau = -0.5 m")  # fmt: skip
    unseen = 0.3
    strip = filmstrip(policy, unseen, seed)
    f3.savefig(figs / "figure3.png")
    f4.savefig(figs / "figure4.png")
    import cv2

    cv2.imwrite(str(figs / f"filmstrip_tau{unseen:+.1f}.png"), cv2.cvtColor(strip, cv2.COLOR_RGB2BGR))
    from torch.utils.tensorboard import SummaryWriter

    with SummaryWriter(str(run_dir)) as w:
        w.add_figure("eval/figure3", f3, res["trials"])
        w.add_figure("eval/figure4", f4, res["trials"])
        w.add_image("eval/filmstrip", strip, res["trials"], dataformats="HWC")
    (run_dir / "results.json").write_text(json.dumps(res, indent=2))
    return res


def report(run_dirs: list[Path], figure: Path | None = None) -> str:
    """The table of several runs' ``results.json`` beside the paper's numbers; with ``figure``, also the
    seed-averaged cost curves of every experiment in one plot saved there (PNG)."""
    from spmt_rl.cartpole_experiment import aggregate_seeds, comparison_figure, report_table

    rows = []
    for d in run_dirs:
        f = Path(d) / "results.json"
        if not f.exists():
            raise FileNotFoundError(f"{f} not found: run `spmt-rl evaluate {d} --generalisation` first")
        rows.append(json.loads(f.read_text()))
    if figure is not None:
        figure.parent.mkdir(parents=True, exist_ok=True)
        comparison_figure(aggregate_seeds(rows)).savefig(figure)
        log.info("figure: %s", figure)
    return report_table(rows)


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
    t.add_argument("--policy-restarts", type=int, default=None,
                   help="further searches per trial from perturbed best parameters (new runs only)")
    t.add_argument("--squash", choices=("sin", "sat"), default=None,
                   help="override the policy's squash: sin (default) or PILCO's gSat (new runs only)")
    e = sub.add_parser("evaluate", help="evaluate a run's policy at its training targets")
    e.add_argument("run_dir", type=Path)
    e.add_argument("--rollouts", type=int, default=10)
    e.add_argument("--generalisation", action="store_true",
                   help="cart-pole: also the paper's protocol (100 rollouts at -1.5, -1.4, ..., 1.5 m), figures")
    r = sub.add_parser("report", help="cart-pole runs' results beside the paper's numbers")
    r.add_argument("run_dirs", type=Path, nargs="+")
    r.add_argument("--figure", type=Path, default=None,
                   help="also save the experiments' seed-averaged cost curves in one plot (PNG)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    if args.command == "train":
        if args.threads:
            import torch

            torch.set_num_threads(args.threads)
        run_dir = args.run_dir or Path("runs") / f"{args.preset}-seed{args.seed}"
        overrides = {} if args.policy_iters is None else {"policy_iters": args.policy_iters}
        if args.squash is not None:
            overrides["squash"] = args.squash
        if args.policy_restarts is not None:
            overrides["policy_restarts"] = args.policy_restarts
        agent = train(args.preset, run_dir, args.trials, args.seed, progress=not args.no_progress, **overrides)
        last = agent.history[-1]
        log.info("done: %d trials, last cost sum %.3f", len(agent.history), last["cost_sum"])
        log.info("logs and checkpoint in %s (tensorboard --logdir %s)", run_dir, run_dir)
    elif args.command == "report":
        sys.stdout.write(report(args.run_dirs, args.figure) + "\n")
    else:
        out = evaluate(args.run_dir, args.rollouts, generalisation=args.generalisation)
        if "generalisation" in out:
            g = out["generalisation"]
            log.info("test targets in [-1.2, 1.2]: mean cost per step %.4f (max %.4f); between training targets "
                     "%.4f; at -0.5: expected %.4f, incurred %.4f", g["mean_cost_covered"], g["max_cost_covered"],
                     g["mean_cost_between"], g["expected_at_-0.5"], g["incurred_at_-0.5"])
        for tau, r in out.get("targets", {}).items():
            log.info(
                "target %s: mean cost per step %.4f ± %s (95%%), last 2 s %.4f, swing-up %.1f s (median)",
                tau, r["mean_cost_per_step"], "n/a" if r["stderr95"] is None else f"{r['stderr95']:.4f}",
                r["mean_cost_per_step_last_2s"], r["swing_up_s"],
            )  # fmt: skip
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
