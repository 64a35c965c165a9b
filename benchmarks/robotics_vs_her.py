"""Success rate against environment steps: SPMT-PILCO beside Stable-Baselines3's SAC (+ HER), same env, same goals.

For a community task run through the adapter (``fetch-reach``: ``FetchReach-v4``; ``reacher`` and
``reacher-joint``: ``Reacher-v5``), on the same machine in one run:

* **SPMT-PILCO**: the preset, trained seed by seed in ``runs/<preset>-seed<S>`` (resumed where it
  exists, as ``spmt-rl train`` does), its policy tested after every trial;
* **SAC**: ``stable_baselines3.SAC`` on the raw env (its own observation, action, reward and control rate),
  every setting SB3's default; on a GoalEnv (FetchReach) with ``HerReplayBuffer`` (``future`` goals, 4 per
  transition) and ``MultiInputPolicy``, on a flat env (Reacher) with ``MlpPolicy``; tested at a list of step
  budgets.

Both are tested on the same held-out goals: the ``--test-goals`` goals the env draws at resets seeded
``--test-seed``, ``--test-seed + 1``, ... (by default those of the goal-conditioned protocol's
evaluation, which no choice of the preset's settings saw), one episode each. An episode succeeds where its
last step ends within the task's distance of the goal (:data:`TASKS`: FetchReach's own ``is_success``, 5 cm;
Reacher's fingertip touching the target, 2 cm). Steps are the env's own (an adapter step of
``action_repeat`` env steps counts as that many). It writes ``results.json`` (every curve with each goal's
final distance, the steps each method first reached ``--level`` success at, their ratio, SB3's version and
settings, wall times) and a figure of success against steps (log scale) to ``--out``, and prints the table.

Usage::

    python benchmarks/robotics_vs_her.py [--preset fetch-reach] [--seeds 1 2 3 4 5] [--her-seeds 1 2 3]
                                         [--her-budgets 500 1000 ...] [--out DIR]

Every curve is kept in ``--out/curves/`` as it is finished, and a run started again skips the curves it
finds there (an SPMT-PILCO curve is also kept after every trial, and carried on from), so an interrupted
benchmark loses at most the SAC curve or the SPMT-PILCO trial it was on, and curves can be run in
parallel processes (``--seeds`` with no seeds runs only SAC) and then pooled by a last run that finds
them all. It needs the ``robotics`` and ``baselines`` extras (``pip install '.[robotics,baselines]'``).
"""

from __future__ import annotations

import argparse
import json
import logging
import platform
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

log = logging.getLogger("robotics_vs_her")

#: the goal-conditioned protocol's test goals: seed EVAL_SEED + 1 (experiments.generic)
TEST_SEED = 12346
#: the test rollouts' reset seeds are drawn from this one (as the protocol does)
ROLLOUT_SEED = 12347
BUDGETS = (250, 500, 1000, 2000, 3000, 5000, 7500, 10000, 15000, 20000)
class Task(NamedTuple):
    """What the baseline needs of a preset's task."""

    env_id: str  #: the raw env SB3 learns on
    goal_env: bool  #: a GoalEnv (SAC + HER), or a flat env (SAC)
    #: the distance (m) within which an episode's last step is a success
    within: float
    #: the preset's targets as the raw env's goals (None: they are already)
    to_raw: Callable[[np.ndarray], np.ndarray] | None = None


def _reacher_fk(q: np.ndarray) -> np.ndarray:
    from spmt_rl.envs.robotics import reacher_fk

    return reacher_fk(q)


#: FetchReach succeeds by its own ``is_success`` (``distance_threshold``, 5 cm); Reacher where the fingertip
#: touches the target (their spheres' radii, 1 cm and 0.9 cm, rounded up). ``reacher-joint`` states the same
#: goals in joint angles: its baseline is Reacher's, on the goals in metres, so one SAC run serves both (copy
#: its curves)
TASKS = {"fetch-reach": Task("FetchReach-v4", True, 0.05), "reacher": Task("Reacher-v5", False, 0.02),
         "reacher-joint": Task("Reacher-v5", False, 0.02, to_raw=_reacher_fk)}


def pilco_curve(preset: str, seed: int, goals: np.ndarray, runs: Path, partial: Path) -> dict:
    """Train the preset's run of ``seed`` trial by trial; its success on ``goals`` after each trial.

    The curve so far is written to ``partial`` after every trial, and a curve found there is carried on from
    (its run directory then holds as many trials as it has points), so an interrupted curve loses at most
    the trial it was on."""
    from spmt_rl.experiments.generic import evaluate_targets
    from spmt_rl.experiments.presets import PRESETS, make_env
    from spmt_rl.experiments.runs import train

    p, within = PRESETS[preset], TASKS[preset].within
    env = make_env(p.env_id, **p.env_kwargs)
    run_dir = runs / f"{preset}-seed{seed}"
    curve = {"seed": seed, "run_dir": str(run_dir), "steps": [], "success": [], "final_distance": [],
             "final_distances": [], "train_wall_s": []}
    if partial.exists():
        curve = json.loads(partial.read_text())
        log.info("PILCO seed %d: carrying on from trial %d (%s)", seed, len(curve["steps"]), partial)
    done = len(curve["steps"])
    start = time.perf_counter() - (curve["train_wall_s"][-1] if done else 0.0)
    for k in range(done + 1, p.trials + 1):
        agent = train(preset, run_dir, trials=k, seed=seed, progress=False)
        if len(agent.rollouts) != k:
            raise SystemExit(f"{run_dir} holds a run of {len(agent.rollouts)} trials, its curve {k - 1}; the "
                             "curve needs a new run directory")
        curve["train_wall_s"].append(time.perf_counter() - start)
        res = evaluate_targets(agent, env, goals, rollouts=1, seed=ROLLOUT_SEED)
        d = np.array([r["final_distance"] for r in res])
        curve["steps"].append(int(sum(len(r["costs"]) for r in agent.rollouts) * env.unwrapped.action_repeat))
        curve["success"].append(float(np.mean(d < within)))
        curve["final_distance"].append(float(d.mean()))
        curve["final_distances"].append(d.round(6).tolist())
        partial.parent.mkdir(parents=True, exist_ok=True)
        partial.write_text(json.dumps(curve, indent=1))
        log.info("PILCO seed %d, trial %d (%d steps): success %.0f %%, final distance %.4f m", seed, k,
                 curve["steps"][-1], 100 * curve["success"][-1], curve["final_distance"][-1])
        start = time.perf_counter() - curve["train_wall_s"][-1]  # evaluation time is not training time
    return curve


def sb3_curve(preset: str, seed: int, goals: np.ndarray, budgets, test_seed: int) -> dict:
    """SAC (SB3 defaults; with HER on a GoalEnv) on the raw env; its success on the same goals at each budget."""
    import gymnasium as gym
    from stable_baselines3 import SAC, HerReplayBuffer
    from stable_baselines3.common.callbacks import BaseCallback

    env_id, goal_env, within, _ = TASKS[preset]
    if goal_env:
        import gymnasium_robotics

        gym.register_envs(gymnasium_robotics)
    env, test_env = gym.make(env_id), gym.make(env_id)

    def goal_and_distance(obs) -> tuple[np.ndarray, float]:
        if goal_env:
            return obs["desired_goal"], float(np.linalg.norm(obs["achieved_goal"] - obs["desired_goal"]))
        u = test_env.unwrapped  # Reacher: the target body's and the fingertip's positions
        target = u.get_body_com("target")[:2]
        return target, float(np.linalg.norm(u.get_body_com("fingertip")[:2] - target))

    def success_rate(model) -> tuple[float, float, list[float]]:
        dist = []
        for k, goal in enumerate(goals):
            obs, _ = test_env.reset(seed=test_seed + k)
            assert np.allclose(goal_and_distance(obs)[0], goal), "the raw env drew another goal than the adapter's"
            for _ in range(test_env.spec.max_episode_steps):
                action, _ = model.predict(obs, deterministic=True)
                obs, _, terminated, truncated, _ = test_env.step(action)
                if terminated or truncated:
                    break
            dist.append(goal_and_distance(obs)[1])
        d = np.array(dist)
        return float(np.mean(d < within)), float(d.mean()), d.round(6).tolist()

    class AtBudgets(BaseCallback):
        def __init__(self):
            super().__init__()
            self.rows, self.train_s, self._t = [], 0.0, time.perf_counter()

        def _on_step(self) -> bool:
            if self.num_timesteps in budgets:
                self.train_s += time.perf_counter() - self._t
                s, d, per_goal = success_rate(self.model)
                self.rows.append((self.num_timesteps, s, d, per_goal, self.train_s))
                log.info("SAC seed %d, %d steps: success %.0f %%, final distance %.4f m (%.0f s)", seed,
                         self.num_timesteps, 100 * s, d, self.train_s)
                self._t = time.perf_counter()
            return True

    if goal_env:
        model = SAC("MultiInputPolicy", env, replay_buffer_class=HerReplayBuffer, seed=seed, device="cpu",
                    replay_buffer_kwargs=dict(n_sampled_goal=4, goal_selection_strategy="future"))
    else:
        model = SAC("MlpPolicy", env, seed=seed, device="cpu")
    cb = AtBudgets()
    model.learn(total_timesteps=max(budgets), callback=cb)
    steps, success, distance, per_goal, wall = map(list, zip(*cb.rows, strict=True))
    return {"seed": seed, "steps": steps, "success": success, "final_distance": distance,
            "final_distances": per_goal, "train_wall_s": wall}


def first_reaching(curve: dict, level: float) -> int | None:
    """The fewest measured steps at which ``curve`` reached ``level`` success (None: never)."""
    return next((s for s, r in zip(curve["steps"], curve["success"], strict=True) if r >= level), None)


def figure(results: dict, path: Path) -> None:
    """Success (left) and mean final distance (right, log scale) against environment steps, a line per seed."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11, 4), tight_layout=True)
    ax, ad = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    methods = (("pilco", f"SPMT-PILCO ({results['pilco_policy']} policy)", "C0"),
               ("her", f"{results['sb3']['label']} (SB3 defaults)", "C3"))
    for key, label, colour in methods:
        for i, c in enumerate(results[key]):
            style = dict(color=colour, alpha=0.6, ms=3, label=label if i == 0 else None)
            ax.plot(c["steps"], np.array(c["success"]) * 100, "o-", **style)
            ad.plot(c["steps"], np.array(c["final_distance"]) * 100, "o-", **style)
    ax.axhline(100 * results["level"], color="0.5", ls=":", lw=1)
    within = results.get("success_within_m")
    ax.set_ylabel(f"success{'' if within is None else f' (within {100 * within:.0f} cm)'} on "
                  f"{results['test_goals']} held-out goals (%)", fontsize=9)
    ax.set_ylim(-3, 103)
    ad.set_yscale("log")
    ad.set_ylabel("mean final distance from the goal (cm, log scale)", fontsize=9)
    for a in (ax, ad):
        a.set_xscale("log")
        a.set_xlabel("environment steps (log scale)")
        a.legend(loc="best", fontsize=8)
    fig.suptitle(f"{results['env']} ({results['preset']}): against experience, one line per seed", fontsize=10)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="fetch-reach", choices=sorted(TASKS))
    ap.add_argument("--seeds", type=int, nargs="*", default=[1, 2, 3, 4, 5], help="SPMT-PILCO training seeds")
    ap.add_argument("--her-seeds", type=int, nargs="*", default=[1, 2, 3], help="SAC (+ HER) seeds (none: skip)")
    ap.add_argument("--her-budgets", type=int, nargs="+", default=list(BUDGETS))
    ap.add_argument("--test-goals", type=int, default=100)
    ap.add_argument("--test-seed", type=int, default=TEST_SEED)
    ap.add_argument("--level", type=float, default=0.9, help="the success rate whose steps are compared")
    ap.add_argument("--runs", type=Path, default=Path("runs"), help="where the SPMT-PILCO runs live")
    ap.add_argument("--out", type=Path, default=None,
                    help="default: runs/robotics/<preset>-vs-her (a GoalEnv), runs/robotics/<preset>-vs-sac")
    ap.add_argument("--figure", type=Path, default=None, help="also save the figure here (e.g. under docs/figures/)")
    args = ap.parse_args(argv)
    task = TASKS[args.preset]
    goal_env = task.goal_env
    label = "SAC + HER" if goal_env else "SAC"
    if args.out is None:
        args.out = Path("runs/robotics") / f"{args.preset}-vs-{'her' if goal_env else 'sac'}"
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%H:%M:%S")
    torch.set_num_threads(1)

    from spmt_rl.experiments.presets import PRESETS, make_env

    p = PRESETS[args.preset]
    goals = make_env(p.env_id, **p.env_kwargs).unwrapped.draw_targets(args.test_goals, args.test_seed)
    def cached(name: str, make) -> dict:
        path = args.out / "curves" / f"{name}.json"
        if path.exists():
            log.info("%s: kept from %s", name, path)
            return json.loads(path.read_text())
        curve = make()
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(curve, indent=1))
        (path.parent / "partial" / path.name).unlink(missing_ok=True)
        return curve

    raw_goals = goals if task.to_raw is None else task.to_raw(goals)
    partial = args.out / "curves" / "partial"
    pilco = [cached(f"{args.preset}-seed{s}", lambda s=s: pilco_curve(args.preset, s, goals, args.runs,
                                                                      partial / f"{args.preset}-seed{s}.json"))
             for s in args.seeds]
    her = [cached(f"{'her' if goal_env else 'sac'}-seed{s}", lambda s=s: sb3_curve(args.preset, s, raw_goals,
                                                                               set(args.her_budgets), args.test_seed))
           for s in args.her_seeds]
    if not pilco or not her:
        log.info("curves kept in %s; run again with every seed to pool them", args.out / "curves")
        return 0

    def steps_to(curves):
        return [first_reaching(c, args.level) for c in curves]

    reached_p, reached_h = steps_to(pilco), steps_to(her)
    def med(xs):
        return float(np.median(xs)) if xs and all(x is not None for x in xs) else None

    import stable_baselines3

    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    results = {
        "env": task.env_id, "preset": args.preset, "test_goals": args.test_goals, "test_seed": args.test_seed,
        "level": args.level, "pilco": pilco, "her": her,
        "pilco_steps_to_level": reached_p, "her_steps_to_level": reached_h,
        "median_ratio_her_over_pilco": (med(reached_h) / med(reached_p)) if med(reached_h) and med(reached_p) else None,
        "success_within_m": task.within, "pilco_policy": p.agent.policy,
        "sb3": {"version": stable_baselines3.__version__, "algorithm": "SAC", "label": label,
                "policy": "MultiInputPolicy" if goal_env else "MlpPolicy",
                "replay_buffer": ("HerReplayBuffer(n_sampled_goal=4, goal_selection_strategy='future')" if goal_env
                                  else "SB3's default ReplayBuffer"),
                "other_settings": "SB3 defaults", "device": "cpu", "torch_threads": 1},
        "commit": commit, "machine": f"{platform.machine()}, one torch thread, {platform.platform()}",
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
    }  # fmt: skip
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(results, indent=2))
    figure(results, args.out / "figures" / "success_vs_steps.png")
    if args.figure is not None:
        figure(results, args.figure)
    lines = [f"{'method':<12} {'seed':>4}  steps to {100 * args.level:.0f} %   success at each measured budget"]
    for name, curves, reached in (("SPMT-PILCO", pilco, reached_p), (label, her, reached_h)):
        for c, r in zip(curves, reached, strict=True):
            pts = ", ".join(f"{s}: {100 * v:.0f}" for s, v in zip(c["steps"], c["success"], strict=True))
            lines.append(f"{name:<12} {c['seed']:>4}  {str(r):>14}   {pts}")
    lines.append(f"median steps to {100 * args.level:.0f} %: SPMT-PILCO {med(reached_p)}, {label} {med(reached_h)}; "
                 f"ratio {results['median_ratio_her_over_pilco']}")
    sys.stdout.write("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
