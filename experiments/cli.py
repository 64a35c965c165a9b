"""``spmt-rl``: train a preset, evaluate a run, report runs beside the paper.

    spmt-rl train --preset cartpole-exp1 [--trials N] [--seed S] [--run-dir DIR]
    spmt-rl train --env [module:]ENV_ID --targets T [T ...] [--policy rbf] [--trials N] [--seed S]
    spmt-rl evaluate RUN_DIR [--rollouts N] [--generalisation] [--test-targets N]
    spmt-rl report RUN_OR_SWEEP_DIR... [--figure PNG] [--figure4 PNG] [--covered M]
    spmt-rl sweep [-m] [experiment=PRESET,...] [seed=...] [experiment.agent.FIELD=...] [hydra options]

This module only parses arguments; the work is done by :mod:`spmt_rl.experiments.runs` and the
protocols. ``train`` on an existing run directory resumes it. ``sweep`` hands its arguments to Hydra
(:mod:`spmt_rl.experiments.sweep`).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from .presets import PRESETS

__all__ = ["main", "report"]

log = logging.getLogger("spmt_rl")


def _results_files(dirs: list[Path]) -> list[Path]:
    """``results.json`` of each run directory; a directory that is not a run (a sweep's) stands for every
    run below it."""
    files = []
    for d in map(Path, dirs):
        f = d / "results.json"
        if f.exists():
            files.append(f)
            continue
        found = sorted(d.rglob("results.json"))
        if not found:
            raise FileNotFoundError(f"no results.json in or below {d}: evaluate its runs first "
                                    f"(`spmt-rl evaluate RUN --generalisation`)")
        files += found
    return files


def report(run_dirs: list[Path], figure: Path | None = None, covered: float | None = None,
           figure4: Path | None = None) -> str:
    """The table of runs' ``results.json`` by the protocol that scored them
    (:func:`~spmt_rl.experiments.protocols.report_rows`): for cart-pole runs, beside the paper's numbers and
    pooled by configuration over their seeds, with ``figure`` the seed-averaged cost curves of every
    experiment in one plot (PNG) and with ``figure4`` the paper's Figure 4 over seeds; with ``covered`` (m),
    every cart-pole run is judged over ``|tau| <= covered`` instead of its preset's range. Arm runs get their
    own table and, with ``figure``, the paper's Figure 6 over seeds; runs of any other env, the goal-conditioned
    protocol's table. A directory that is not a run (a sweep's) stands for every evaluated run below it."""
    from .protocols import report_rows

    rows = [json.loads(f.read_text()) for f in _results_files(run_dirs)]
    return report_rows(rows, figure, covered=covered, figure4=figure4)


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {value}")
    return value


def _positive_float(text: str) -> float:
    value = float(text)
    if not 0 < value < float("inf"):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text}")
    return value


def _target(text: str) -> list[float]:
    try:
        return [float(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"a target is a number or comma-separated numbers, got {text!r}") from None


def _non_negative(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be a non-negative integer, got {value}")
    return value


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="spmt-rl", description=__doc__.split("\n\n")[0])
    parser.add_argument("--debug", action="store_true", help="show the traceback of an error")
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("sweep", help="train and evaluate many runs with Hydra (spmt-rl sweep --help)",
                   add_help=False)
    presets = "\n".join(f"  {k:<26} {p.description}" for k, p in PRESETS.items())
    t = sub.add_parser("train", help="train (or resume) a preset", epilog=f"presets:\n{presets}",
                       formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    which = t.add_mutually_exclusive_group(required=True)
    which.add_argument("--preset", choices=sorted(PRESETS), metavar="PRESET")
    which.add_argument("--env", metavar="ENV_ID",
                       help="any registered env that ships a GoalEnvSpec (module:ENV_ID imports module first, from "
                            "the installed packages or the current directory), with --targets")
    t.add_argument("--targets", nargs="+", type=_target, default=None, metavar="T",
                   help="with --env: the training targets, each a number or comma-separated numbers (T > 1)")
    t.add_argument("--policy", default=None, help="with --env: the policy's registered name (default: rbf)")
    t.add_argument("--trials", type=_positive, default=None, help="total trials (default: the preset's)")
    t.add_argument("--seed", type=_non_negative, default=0)
    t.add_argument("--run-dir", type=Path, default=None, help="default: runs/<preset>-seed<S>")
    t.add_argument("--no-progress", action="store_true")
    t.add_argument("--threads", type=_positive, default=None,
                   help="torch threads per process (default: the preset's, else torch's choice; new runs only)")
    t.add_argument("--workers", type=_positive, default=None,
                   help="processes sharing each policy search, the training targets split between them "
                        "(default: the preset's; new runs only)")
    t.add_argument("--compile", action=argparse.BooleanOptionalAction, default=None,
                   help="compile the policy search's propagation with torch.compile (default: the preset's; "
                        "new runs only)")
    t.add_argument("--policy-iters", type=_positive, default=None, help="L-BFGS iterations per policy search")
    t.add_argument("--policy-restarts", type=_non_negative, default=None,
                   help="further searches per trial from perturbed best parameters (new runs only)")
    t.add_argument("--squash", choices=("sin", "sat"), default=None,
                   help="the policy's squash: sin (default) or PILCO's gSat (new runs only)")
    e = sub.add_parser("evaluate", help="evaluate a run by its experiment's protocol")
    e.add_argument("run_dir", type=Path)
    e.add_argument("--rollouts", type=_positive, default=None,
                   help="test rollouts per target, arm: per block (default: the protocol's: cart-pole 100, arm 10, "
                        "any other env 20)")
    e.add_argument("--generalisation", action="store_true",
                   help="cart-pole: also the paper's protocol (100 rollouts at -1.5, -1.4, ..., 1.5 m), figures")
    e.add_argument("--test-targets", type=_positive, default=None, metavar="N",
                   help="goal-conditioned protocol: test targets (default: the preset's, else 10)")
    r = sub.add_parser("report", help="cart-pole runs' results beside the paper's numbers, pooled over seeds "
                                      "(arm runs: per block and the tower test, pooled over seeds)")
    r.add_argument("run_dirs", type=Path, nargs="+", help="run directories, or sweep directories (every run below)")
    r.add_argument("--figure", type=Path, default=None,
                   help="also save the experiments' seed-averaged cost curves in one plot (PNG; arm runs: the "
                        "seed-averaged distance curves per block, Figure 6)")
    r.add_argument("--figure4", type=Path, default=None,
                   help="also save the paper's Figure 4 over seeds: predicted against incurred cost per step at "
                        "tau = -0.5 m, one panel per experiment (PNG)")
    r.add_argument("--covered", type=_positive_float, default=None, metavar="M",
                   help="judge every run over the test targets with |tau| <= M (m) instead of its preset's "
                        "range (the paper's 1.2; cartpole-auto: 1.5), to compare experiments over one range")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the command; user errors print one line to stderr and return 2 (``--debug``: the traceback)."""
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["sweep"]:  # Hydra parses the rest (its overrides, -m, --help, --cfg)
        from .sweep import main as sweep

        return sweep(argv[1:])
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%Y-%m-%d %H:%M:%S")
    try:
        return _run(args)
    except (ValueError, TypeError, FileNotFoundError) as e:
        if args.debug:
            raise
        sys.stderr.write(f"spmt-rl {args.command}: error: {e}\n")
        return 2


def _run(args: argparse.Namespace) -> int:
    if args.command == "train":
        from .runs import train

        if args.env is not None:
            if not args.targets:
                raise ValueError("--env needs --targets: the training targets of your task")
            from .presets import env_preset
            from .protocols import bare_env_id

            config = env_preset(args.env, args.targets, args.policy or "rbf", args.trials or 10)
            name = "env-" + bare_env_id(args.env)
        elif args.targets is not None or args.policy is not None:
            raise ValueError("--targets and --policy go with --env; a preset has its own")
        else:
            config, name = None, args.preset
        run_dir = args.run_dir or Path("runs") / f"{name}-seed{args.seed}"
        names = {"policy_iters": args.policy_iters, "policy_restarts": args.policy_restarts, "squash": args.squash,
                 "threads": args.threads, "search_workers": args.workers, "compile": args.compile}
        overrides = {k: v for k, v in names.items() if v is not None}
        agent = train(name, run_dir, args.trials, args.seed, progress=not args.no_progress, config=config, **overrides)
        log.info("done: %d trials, last cost sum %.3f", len(agent.history), agent.history[-1]["cost_sum"])
        log.info("logs and checkpoint in %s (tensorboard --logdir %s)", run_dir, run_dir)
    elif args.command == "report":
        sys.stdout.write(report(args.run_dirs, args.figure, args.covered, args.figure4) + "\n")
    else:
        from .runs import evaluate

        options = {"generalisation": True} if args.generalisation else {}
        if args.test_targets is not None:
            options["test_targets"] = args.test_targets
        out = evaluate(args.run_dir, args.rollouts, **options)
        for tau, r in out.get("targets", {}).items():
            log.info(
                "target %s: mean cost per step %.4f ± %s (95%%), last 2 s %.4f, swing-up %.1f s (median)",
                tau, r["mean_cost_per_step"], "n/a" if r["stderr95"] is None else f"{r['stderr95']:.4f}",
                r["mean_cost_per_step_last_2s"], r["swing_up_s"],
            )  # fmt: skip
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
