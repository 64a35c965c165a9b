"""Time to policy: train a preset from scratch and evaluate it, with the wall time of every phase.

Prints, per trial, the data size, the model fit and policy search times, the L-BFGS iterations and
evaluations of J + dJ (line-search trial points included), the time per evaluation and whether a
restart won; then the totals per phase (model fit, policy search, rollouts, evaluation, the rest)
and the evaluation counts, with how many iterations the searches ran after their objective had come
within 0.1 % (0.01 %) of its final value. The run directory is kept, so the run can be inspected or resumed.

Usage::

    python benchmarks/bench_train.py [--preset cartpole-exp1] [--seed 0] [--trials N] [--threads T] [--workers W]
                                     [--[no-]compile] [--rollouts 100] [--run-dir DIR] [--json FILE]

With the defaults this is the paper's Experiment 1 as ``make train`` runs it (several hours on a
2-core machine today); ``--trials 3`` gives a quick look at the first trials.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import tempfile
import time
from pathlib import Path

import torch


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="cartpole-exp1")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--trials", type=int, default=None, help="default: the preset's")
    ap.add_argument("--threads", type=int, default=None, help="torch threads per process (default: the preset's)")
    ap.add_argument("--workers", type=int, default=None,
                    help="processes sharing each policy search (default: the preset's)")
    ap.add_argument("--compile", action=argparse.BooleanOptionalAction, default=None,
                    help="propagation through torch.compile (default: the preset's)")
    ap.add_argument("--rollouts", type=int, default=100, help="test rollouts per training target")
    ap.add_argument("--run-dir", type=Path, default=None, help="an empty or new directory (default: a temporary one)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)

    from spmt_rl.experiments.runs import evaluate, load_agents, train
    from spmt_rl.moments._kernel import extension_available

    logging.basicConfig(level=logging.WARNING)
    names = {"threads": args.threads, "search_workers": args.workers, "compile": args.compile}
    overrides = {k: v for k, v in names.items() if v is not None}
    run_dir = args.run_dir or Path(tempfile.mkdtemp(prefix="bench_train_"))
    if run_dir.exists() and any(run_dir.iterdir()):
        ap.error(f"{run_dir} is not empty: time to policy is measured from scratch")
    t0 = time.perf_counter()
    train(args.preset, run_dir, args.trials, args.seed, progress=False, **overrides)
    t_train = time.perf_counter() - t0
    t0 = time.perf_counter()
    evaluate(run_dir, rollouts=args.rollouts)
    t_eval = time.perf_counter() - t0

    agents = load_agents(run_dir)
    rows = [h for a in agents for h in a.history]
    cfg = agents[0].config
    print(f"preset {args.preset}, seed {args.seed}, {len(rows)} trials, torch {torch.__version__}, "
          f"{torch.get_num_threads()} thread(s) x {cfg.search_workers} process(es) per search; "
          f"C++ kernel {'on' if extension_available() else 'off'}; compile {'on' if cfg.compile else 'off'}; "
          f"run directory {run_dir}")
    print(f"{'trial':>5} {'N':>5} {'sparse':>6} {'fit s':>7} {'search s':>9} {'iters':>6} {'evals':>6} "
          f"{'s/eval':>7} {'objective':>10} {'restart':>8}")
    for h in rows:
        if h["kind"] != "policy":
            print(f"{h['trial']:>5} {'':>5} {'':>6} {'':>7} {'':>9} {'':>6} {'':>6} {'':>7} {'(random)':>10}")
            continue
        ro = h.get("policy_restart_objectives")
        won = "-" if not ro else ("won" if min(ro[1:]) < ro[0] else "lost")
        print(f"{h['trial']:>5} {h['num_data']:>5} {str(h['sparse']):>6} {h['model_fit_s']:>7.1f} "
              f"{h['policy_search_s']:>9.1f} {h['policy_iterations']:>6} {h['policy_evaluations']:>6} "
              f"{h['policy_search_s'] / max(1, h['policy_evaluations']):>7.3f} {h['policy_objective']:>10.3f} {won:>8}")
    phases = {k: sum(h.get(f"{k}_s", 0.0) for h in rows) for k in ("model_fit", "policy_search", "rollout")}
    phases["evaluation"] = t_eval
    phases["other"] = t_train - sum(phases[k] for k in ("model_fit", "policy_search", "rollout"))
    total = t_train + t_eval
    print(f"\nwall time {total:.0f} s ({total / 60:.1f} min): " + ", ".join(
        f"{k} {v:.0f} s ({100 * v / total:.0f} %)" for k, v in phases.items()))
    policy = [h for h in rows if h["kind"] == "policy"]
    evals = sum(h["policy_evaluations"] for h in policy)
    iters = sum(h["policy_iterations"] for h in policy)
    restarts = sum(len(h.get("policy_restart_objectives") or [None]) - 1 for h in policy)
    won = sum(1 for h in policy if h.get("policy_restart_objectives")
              and min(h["policy_restart_objectives"][1:]) < h["policy_restart_objectives"][0])
    print(f"evaluations of J + dJ: {evals} in {iters} L-BFGS iterations ({evals / max(1, iters):.2f} per iteration), "
          f"{phases['policy_search'] / max(1, evals):.3f} s each; restarts run {restarts}, won {won}")
    # iterations past convergence: how many iterations each search ran after its best objective first came
    # within a relative tol of its final value
    traces = [t for h in policy for t in h.get("policy_search_traces") or [] if t]
    total_it = sum(len(t) for t in traces)
    past = {}
    for tol in (1e-3, 1e-4):
        past[tol] = sum(len(t) - next(i for i, b in enumerate(t) if b - t[-1] <= tol * abs(t[-1])) - 1
                        for t in traces)  # fmt: skip
    if total_it:
        share = {tol: 100 * n / total_it for tol, n in past.items()}
        print(f"iterations after the objective came within 0.1 % of its final value: {past[1e-3]} of {total_it} "
              f"({share[1e-3]:.0f} %); within 0.01 %: {past[1e-4]} ({share[1e-4]:.0f} %)")
    if args.json:
        args.json.write_text(json.dumps({"preset": args.preset, "seed": args.seed, "threads": torch.get_num_threads(),
                                         "search_workers": cfg.search_workers, "compile": cfg.compile,
                                         "wall_s": total, "phases_s": phases, "evaluations": evals,
                                         "iterations": iters, "restarts": restarts, "restarts_won": won,
                                         "iterations_past_0.1%": past[1e-3], "iterations_past_0.01%": past[1e-4],
                                         "run_dir": str(run_dir)}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
