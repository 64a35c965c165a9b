"""Probe (issue 6): can other restarts leave the local optimum of Exp. 1 seed 2?

Seed 2's policy swings up towards theta = -pi for tau < 0 and towards +pi for tau > 0 and fails at
tau = 0 (objective 15.5 against 9 for seeds 0 and 1). This probe tries, on a copy of a checkpoint, the
two restarts the protocol does not use, each followed by one L-BFGS search of ``--iters`` iterations:

    fresh: a fresh random policy (``SPMTPILCO._new_policy`` with another seed), after refitting the GP
           on all rollouts of the checkpoint;
    noise: the checkpoint's policy plus NOISE * N(0, 1) on every parameter, with the checkpoint's GP.
    replay: continue the checkpoint by the protocol until ``--until`` trials, refit the GP as the next
           trial would, then run that trial's search several ways, each from the same policy: the
           protocol's own search (first search plus its restarts, from the same RNG state), one plain
           search from the policy plus NOISE * N(0, 1) for each seed and noise level, and one from a
           fresh random policy for each seed. Prints, per search, the predicted cost sum and the
           predicted final mean angle over pi at each training target (its sign is the swing direction).
    branch: continue the checkpoint by the protocol until ``--until`` trials, refit, run one plain search
           from the policy plus NOISE * N(0, 1) (the first ``--noise`` and ``--seeds`` values), then go on by
           the protocol from that policy for ``--more`` trials: a beam of two, had it kept this candidate.
    continue: go on by the protocol from a checkpoint (e.g. one a branch wrote with ``--save``) for
           ``--more`` trials, printing as branch does.
    generalise: the paper's evaluation of a checkpoint's policy (100 rollouts at each of the 31 test
           targets, as ``spmt-rl evaluate --generalisation``); prints the covered and between-target means
           and the cost per step and last-2-s cost at every covered target.

Usage (from the repository root)::

    .venv/bin/python docs/probes/probe_restarts.py fresh CHECKPOINT --seeds 101 102
    .venv/bin/python docs/probes/probe_restarts.py noise CHECKPOINT --noise 0.5 1.0
    .venv/bin/python docs/probes/probe_restarts.py replay CHECKPOINT --until 4 --noise 0.1 --seeds 1 2 3
    .venv/bin/python docs/probes/probe_restarts.py branch CHECKPOINT --until 4 --noise 0.1 --seeds 3 --more 4 \
        --save /tmp/branch.pt
    .venv/bin/python docs/probes/probe_restarts.py continue /tmp/branch.pt --more 4 --save /tmp/branch.pt
    .venv/bin/python docs/probes/probe_restarts.py generalise /tmp/branch.pt

The README's figures came from these procedures (the first two run as ad-hoc scripts at the time);
their output is kept beside this file: ``probe_fresh_restarts.out`` (seed 2 after trial 10),
``probe_restart_noise.out`` (its final checkpoint, stopped after the first noise level) and
``probe_replay_trial4.out`` (replay mode from the checkpoint after trial 2, committed in 9326475) and
``probe_branch_trial4.out`` (branch mode from the same checkpoint; the checkpoint it saved after trial 10
is ``branch_exp1_seed2.pt``, which ``continue`` resumes).
"""

from __future__ import annotations

import argparse
import logging
import time
import warnings

import gymnasium as gym
import numpy as np
import torch

import spmt_rl  # noqa: F401  (registers SPMTCartPole-v0)
from spmt_rl.agents import SPMTPILCO
from spmt_rl.agents.spmt_pilco import _assign
from spmt_rl.cartpole_experiment import agent_policy, evaluate_generalisation, rollout_costs, target_masks


def real_cost_sums(agent: SPMTPILCO, rollouts: int) -> np.ndarray:
    """Mean real cost sum per training target, `(n,)`, over ``rollouts`` rollouts in one vector env."""
    costs = rollout_costs(agent_policy(agent), agent.training_targets[:, 0], rollouts, agent.config.horizon, seed=0)
    return costs.sum(-1).mean(-1)


def fresh_policy(agent: SPMTPILCO, seed: int) -> None:
    """Replace the agent's policy by a fresh random one (``SPMTPILCO._new_policy``) drawn with ``seed``."""
    agent.generator = torch.Generator().manual_seed(seed)
    saved, agent.config.seed = agent.config.seed, seed
    agent.policy = agent._new_policy()
    agent.config.seed = saved


def search_fresh(agent: SPMTPILCO, seeds: list[int], iters: int, rollouts: int) -> None:
    """One L-BFGS search of ``iters`` iterations from a fresh random policy per seed; print each result."""
    for seed in seeds:
        fresh_policy(agent, seed)
        t0 = time.perf_counter()
        res = agent.optimize_policy(iters)
        print(f"fresh seed {seed}: objective {res['objective']:.3f} after {res['iterations']} iterations, "
              f"{time.perf_counter() - t0:.0f} s", flush=True)
        show(f"fresh seed {seed}", agent, rollouts)


def perturb(params: list[torch.Tensor], start: list[torch.Tensor], scale: float, gen: torch.Generator) -> None:
    """Set ``params`` to ``start`` plus ``scale * N(0, 1)`` drawn from ``gen``."""
    _assign(params, [v + scale * torch.randn(v.shape, generator=gen, dtype=v.dtype) for v in start])


def show(tag: str, agent: SPMTPILCO, rollouts: int) -> None:
    traj = agent.predict_trajectory(agent.training_targets)
    pred = traj["cost_mean"].sum(-1)
    theta = traj["state_mean"][:, -1, list(agent.spec.state_names).index("theta")] / np.pi
    line = f"{tag}: predicted {np.round(pred, 2)} mean {pred.mean():.2f}, final theta/pi {np.round(theta, 2)}"
    if rollouts:
        line += f" real {np.round(real_cost_sums(agent, rollouts), 2)}"
    print(line, flush=True)


def search_perturbed(agent: SPMTPILCO, params: list[torch.Tensor], start: list[torch.Tensor], scale: float,
                     gen: torch.Generator, iters: int, tag: str) -> None:
    """One L-BFGS search of ``iters`` iterations from ``start`` + ``scale * N(0, 1)`` (drawn from ``gen``)."""
    perturb(params, start, scale, gen)
    t0 = time.perf_counter()
    res = agent.optimize_policy(iters)
    print(f"{tag}: objective {res['objective']:.3f}, {time.perf_counter() - t0:.0f} s", flush=True)
    show(tag, agent, 0)


def branch(agent: SPMTPILCO, params: list[torch.Tensor], start: list[torch.Tensor], args) -> None:
    """Search from ``start`` + noise once, then continue by the protocol for ``args.more`` trials."""
    scale, seed = args.noise[0], args.seeds[0]
    search_perturbed(agent, params, start, scale, torch.Generator().manual_seed(seed), args.iters,
                     f"branch noise {scale} seed {seed}")
    go_on(agent, args.more, args.save)


def go_on(agent: SPMTPILCO, more: int, save: str | None) -> None:
    """``more`` trials by the protocol, printing each trial's searches and predictions; save after each."""

    def report(agent: SPMTPILCO, event: str, rec: dict) -> None:
        if event == "rollout":
            print(f"trial {rec['trial']}: objective {rec['policy_objective']:.3f} (searches "
                  f"{np.round(rec.get('policy_restart_objectives', []), 2)}), rollout at target "
                  f"{rec['target_index']} cost {rec['cost_sum']:.3f}, {rec['policy_search_s']:.0f} s", flush=True)
            show(f"after trial {rec['trial']}", agent, 0)
            if save:
                agent.save(save)

    agent.learn(len(agent.rollouts) + more, callback=report)


def generalise(agent: SPMTPILCO) -> None:
    """Print the paper's evaluation of the agent's policy over the covered test targets."""
    g = evaluate_generalisation(agent_policy(agent), rollouts=100)
    t, m = np.array(g["targets"]), np.array(g["mean_cost_per_step"])
    last = np.array(g["mean_cost_last_2s"])
    c, between = target_masks(t, agent.training_targets[:, 0])
    print(f"cost per step over [-1.2, 1.2]: mean {m[c].mean():.4f}, max {m[c].max():.4f}; "
          f"between training targets {m[between].mean():.4f}", flush=True)
    print("per target:", " ".join(f"{x:+.1f}:{y:.2f}" for x, y in zip(t[c], m[c], strict=True)), flush=True)
    print("last 2 s:  ", " ".join(f"{x:+.1f}:{y:.2f}" for x, y in zip(t[c], last[c], strict=True)), flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("mode", choices=["fresh", "noise", "replay", "branch", "continue", "generalise"])
    ap.add_argument("checkpoint")
    ap.add_argument("--seeds", type=int, nargs="+", default=[101, 102],
                    help="fresh: policy seeds; replay: perturbation seeds; branch: its perturbation seed (the first)")
    ap.add_argument("--noise", type=float, nargs="+", default=[0.5, 1.0],
                    help="noise, replay: perturbation scales; branch: its scale (the first)")
    ap.add_argument("--fresh-seeds", type=int, nargs="*", default=[], help="replay: fresh policies' seeds")
    ap.add_argument("--iters", type=int, default=150, help="L-BFGS iterations per search")
    ap.add_argument("--rollouts", type=int, default=5, help="real rollouts per target (fresh mode)")
    ap.add_argument("--until", type=int, default=4, help="replay, branch: trials to reach by the protocol first")
    ap.add_argument("--more", type=int, default=4, help="branch, continue: protocol trials to run")
    ap.add_argument("--save", default=None, help="branch, continue: checkpoint written after every trial")
    args = ap.parse_args()
    warnings.filterwarnings("ignore")
    torch.set_num_threads(1)
    env = gym.make("SPMTCartPole-v0")
    agent = SPMTPILCO.load(args.checkpoint, env=env, progress=False)
    print(f"{len(agent.rollouts)} rollouts, GP on {agent.model.num_data} transitions", flush=True)
    if args.mode == "generalise":
        generalise(agent)
    elif args.mode == "continue":
        logging.basicConfig(level=logging.INFO, format="%(message)s")
        show("checkpoint policy", agent, 0)
        go_on(agent, args.more, args.save)
    elif args.mode == "fresh":
        t0 = time.perf_counter()
        fit = agent.model.fit(*agent._dataset())
        print(f"refit on {fit.num_data} transitions in {time.perf_counter() - t0:.0f} s", flush=True)
        show("checkpoint policy", agent, args.rollouts)
        search_fresh(agent, args.seeds, args.iters, args.rollouts)
    elif args.mode in ("replay", "branch"):
        logging.basicConfig(level=logging.INFO, format="%(message)s")
        t0 = time.perf_counter()
        agent.learn(args.until)
        print(f"protocol to {len(agent.rollouts)} trials in {time.perf_counter() - t0:.0f} s; cost sums "
              f"{[round(h['cost_sum'], 3) for h in agent.history]}", flush=True)
        fit = agent.model.fit(*agent._dataset())
        print(f"refit on {fit.num_data} transitions", flush=True)
        show("policy before the search", agent, 0)
        params = [p for p in agent.policy.parameters() if p.requires_grad]
        start = [p.detach().clone() for p in params]
        if args.mode == "branch":
            branch(agent, params, start, args)
            return
        t0 = time.perf_counter()
        res = agent.search_policy()
        searches = np.round(res.get("restart_objectives", []), 2)
        print(f"protocol search: objective {res['objective']:.3f} (searches {searches}), "
              f"{time.perf_counter() - t0:.0f} s", flush=True)
        show("protocol search", agent, 0)
        for scale in args.noise:
            for seed in args.seeds:
                search_perturbed(agent, params, start, scale, torch.Generator().manual_seed(seed), args.iters,
                                 f"noise {scale} seed {seed}")
        search_fresh(agent, args.fresh_seeds, args.iters, 0)
    else:
        show("checkpoint policy", agent, 0)
        params = [p for p in agent.policy.parameters() if p.requires_grad]
        best = [p.detach().clone() for p in params]
        gen = torch.Generator().manual_seed(7)
        for scale in args.noise:
            search_perturbed(agent, params, best, scale, gen, args.iters, f"noise {scale}")


if __name__ == "__main__":
    main()
