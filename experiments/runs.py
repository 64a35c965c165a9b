"""Run directories: train (or resume) a preset, and evaluate the result by its env's protocol.

A run directory holds ``preset.json`` (the preset and the overrides it was started with),
``checkpoint.pt`` (written after every trial), TensorBoard event files and, after ``evaluate``,
``evaluation.json``, ``results.json`` and ``figures/``. A preset with independent controllers keeps
one sub-directory per training target, ``target<tau>``. ``train`` on an existing run directory
resumes it with its saved configuration.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from spmt_rl.agents import SPMTPILCO, check_config

from .presets import PRESETS, Preset, make_env
from .protocols import protocol_for

__all__ = ["EVAL_SEED", "JOB_FILE", "evaluate", "load_agents", "read_preset", "train", "train_and_evaluate"]

log = logging.getLogger(__name__)


def _preset(name: str) -> Preset:
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}")
    return PRESETS[name]


def train(preset: str, run_dir: Path, trials: int | None = None, seed: int = 0, progress: bool = True,
          config: Preset | None = None, **overrides) -> SPMTPILCO:
    """Train (or resume) ``preset`` in ``run_dir``.

    Args:
        preset: a name of :data:`~spmt_rl.experiments.presets.PRESETS`, or with ``config`` the name of that
            experiment.
        run_dir: the run directory (created if needed).
        trials: total trials (default: the preset's), per controller for independent presets.
        seed: the run's seed.
        progress: show progress bars.
        config: the experiment itself (e.g. a preset with any of its fields changed, as ``spmt-rl sweep``
            composes it); default: the preset named ``preset``.
        overrides: :class:`~spmt_rl.agents.AgentConfig` fields that replace the preset's (new runs only:
            a resumed run keeps the configuration saved in its checkpoint).

    Returns:
        The agent (the last one for independent presets, whose agents live in ``run_dir/target<tau>``).

    Raises:
        ValueError: an unknown preset or setting, a setting out of range (checked before anything is
            written), ``run_dir`` holds a run of another preset, configuration, seed or overrides, or it (or a
            folder above it) is a file.
    """
    p = _preset(preset) if config is None else config
    run_dir = Path(run_dir)
    file = next((d for d in (run_dir, *run_dir.parents) if d.exists() and not d.is_dir()), None)
    if file is not None:
        raise ValueError(f"the run directory {run_dir} cannot be made: {file} is a file")
    trials = p.trials if trials is None else trials
    if isinstance(trials, bool) or not isinstance(trials, int) or trials < 1:
        raise ValueError(f"trials must be a positive integer, got {trials!r}")
    try:
        config = replace(p.agent, seed=seed, **overrides)
    except TypeError:
        raise ValueError(f"unknown agent settings {sorted(set(overrides) - set(asdict(p.agent)))}") from None
    n = len(config.training_targets)
    if p.independent:  # controller i of seed s: seed s * n + i, so no two runs share a controller seed
        targets = config.training_targets
        configs = [replace(config, training_targets=[t], seed=seed * n + i) for i, t in enumerate(targets)]
    else:
        configs = [config]
    env = make_env(p.env_id, **p.env_kwargs)
    for c in configs:  # every setting is checked before anything is written
        check_config(c, env)
    _claim(run_dir, preset, p, seed, overrides)
    agent = None
    for i, c in enumerate(configs):
        sub = _sub_run(run_dir, c.training_targets[0]) if p.independent else run_dir
        if p.independent:
            log.info("independent controller %d/%d: target %s in %s", i + 1, n, c.training_targets[0], sub)
        agent = _train_one(env, c, sub, trials, progress)
    return agent


def _claim(run_dir: Path, preset: str, p: Preset, seed: int, overrides: dict) -> None:
    """Write ``preset.json`` for a new run; for an existing one, refuse another preset, configuration, seed
    or overrides."""
    saved = run_dir / "preset.json"
    if not saved.exists():
        run_dir.mkdir(parents=True, exist_ok=True)
        saved.write_text(json.dumps({"name": preset, **asdict(p), "seed": seed, "overrides": overrides}, indent=2))
        return
    old = json.loads(saved.read_text())
    diff = []
    if old.get("name") != preset:
        diff.append(f"preset {old.get('name')!r} (now {preset!r})")
    if old.get("seed", seed) != seed:
        diff.append(f"seed {old.get('seed')} (now {seed})")
    new = json.loads(json.dumps(asdict(p)))  # as saved: tuples become lists
    for key in ("env_id", "trials", "independent", "env_kwargs"):
        if key in old and old[key] != new[key]:
            diff.append(f"{key} = {old[key]!r} (now {new[key]!r})")
    if "agent" in old:
        diff += [f"{k} = {old['agent'].get(k)!r} (now {v!r})" for k, v in new["agent"].items()
                 if k != "seed" and k in old["agent"] and old["agent"][k] != v]
    before = old.get("overrides") or {}
    changed = {k: (before.get(k), v) for k, v in overrides.items() if before.get(k) != v}
    diff += [f"{k} = {a!r} (now {b!r})" for k, (a, b) in changed.items()]
    if diff:
        raise ValueError(f"{run_dir} holds a run made with " + ", ".join(diff)
                         + "; resume it with its own settings, or choose another --run-dir")


def _sub_run(run_dir: Path, tau) -> Path:
    return run_dir / f"target{float(np.asarray(tau).reshape(-1)[0]):+.2f}"


def _train_one(env, config, run_dir: Path, trials: int, progress: bool) -> SPMTPILCO:
    ckpt = run_dir / "checkpoint.pt"
    if ckpt.exists():
        log.info("resuming %s", ckpt)
        agent = SPMTPILCO.load(ckpt, env, log_dir=run_dir, progress=progress)
    else:
        agent = SPMTPILCO.from_config(env, config, log_dir=run_dir, progress=progress)
    return agent.learn(trials)


def read_preset(run_dir: Path) -> dict[str, Any]:
    """The ``preset.json`` of a run directory."""
    f = Path(run_dir) / "preset.json"
    if not f.exists():
        raise FileNotFoundError(f"no preset.json in {run_dir} (not a run directory of `spmt-rl train`)")
    return json.loads(f.read_text())


def load_agents(run_dir: Path, env=None) -> list[SPMTPILCO]:
    """The trained agents of a run: one, or one per training target for independent presets."""
    run_dir = Path(run_dir)
    preset = read_preset(run_dir)
    env = env or make_env(preset["env_id"], **preset.get("env_kwargs", {}))
    targets = preset["agent"]["training_targets"]
    dirs = [_sub_run(run_dir, t) for t in targets] if preset.get("independent") else [run_dir]
    for d in dirs:
        if not (d / "checkpoint.pt").exists():
            raise FileNotFoundError(f"no checkpoint.pt in {d}")
    return [SPMTPILCO.load(d / "checkpoint.pt", env, progress=False) for d in dirs]


#: What :func:`train_and_evaluate` writes last: a run directory with it is finished.
JOB_FILE = "job.json"


def train_and_evaluate(preset: str, run_dir: Path, seed: int = 0, config: Preset | None = None,
                       rollouts: int | None = None, generalisation: bool = True,
                       generalisation_rollouts: int | None = None, progress: bool = False) -> dict[str, Any]:
    """One job of a sweep: train (resuming from the run's checkpoint), then evaluate by the env's protocol,
    then write :data:`JOB_FILE`. A run directory that has that file is finished and is left as it is.

    Args:
        preset, run_dir, seed, config: as for :func:`train`.
        rollouts: test rollouts (per training target; arm: per block); default: the protocol's.
        generalisation: cart-pole: also the paper's protocol (see :func:`evaluate`), with
            ``generalisation_rollouts`` per test target (default: the protocol's); ignored by the protocols
            without it.
        progress: show progress bars.

    Returns:
        The contents of :data:`JOB_FILE`: ``status`` (``"finished"``, or ``"finished earlier"`` when the run
        was already complete), ``trials`` and the wall times of this call's training and evaluation (s);
        for a resumed run, of the training since the resume (``results.json``'s ``wall_time_s`` sums every
        trial's).
    """
    run_dir = Path(run_dir)
    done = run_dir / JOB_FILE
    if done.exists():
        job = json.loads(done.read_text())
        log.info("%s: finished earlier (%s), nothing to do", run_dir, JOB_FILE)
        return {**job, "status": "finished earlier"}
    t0 = time.perf_counter()
    agent = train(preset, run_dir, seed=seed, progress=progress, config=config)
    t1 = time.perf_counter()
    protocol = protocol_for((config or _preset(preset)).env_id)
    options = {"generalisation": generalisation, "generalisation_rollouts": generalisation_rollouts}
    evaluate(run_dir, rollouts, **{k: v for k, v in options.items() if k in protocol.evaluate_options})
    job = {"status": "finished", "trials": len(agent.history), "train_s": t1 - t0,
           "evaluate_s": time.perf_counter() - t1}
    tmp = done.with_suffix(".tmp")
    tmp.write_text(json.dumps(job, indent=2))
    tmp.replace(done)  # atomic: a job killed before this line is not finished
    return job


#: The seed of the test rollouts.
EVAL_SEED = 12345


def evaluate(run_dir: Path, rollouts: int | None = None, seed: int = EVAL_SEED, **options) -> dict[str, Any]:
    """Evaluate a run by its env's protocol (:func:`~spmt_rl.experiments.protocols.protocol_for`): the paper's
    for the cart-pole (``evaluation.json`` at the training targets; with ``generalisation=True`` the paper's
    whole protocol, :func:`~spmt_rl.experiments.cartpole.evaluate_cartpole`), block stacking for the arm
    (:func:`~spmt_rl.experiments.arm.evaluate_arm`), and the goal-conditioned protocol for every other env
    (:func:`~spmt_rl.experiments.generic.evaluate_generic`).

    Args:
        run_dir: the run directory.
        rollouts: test rollouts (per target; arm: per block); default: the protocol's.
        seed: the test rollouts' seed.
        options: the protocol's own options (the cart-pole's ``generalisation``, ``generalisation_rollouts``; the
            goal-conditioned protocol's ``test_targets``). The run's preset may set defaults of its own for these
            and for ``rollouts`` (:attr:`~spmt_rl.experiments.presets.Preset.evaluation`).

    It runs on the run's own torch thread count (the agent's ``threads``, where set; restored after), as
    training did: the predicted costs depend on it at rounding level, so a run evaluated again, alone or
    at the end of its training, gives the same numbers.

    Raises:
        ValueError: an option the run's protocol does not take.
    """
    run_dir = Path(run_dir)
    preset = read_preset(run_dir)
    protocol = protocol_for(preset["env_id"])
    own = dict(preset.get("evaluation") or {})  # the experiment's defaults; given options win
    own_rollouts = own.pop("rollouts", None)
    rollouts = own_rollouts if rollouts is None else rollouts
    options = {**own, **{k: v for k, v in options.items() if v is not None}}
    protocol.check_options("evaluate", options)
    env = make_env(preset["env_id"], **(preset.get("env_kwargs") or {}))
    agents = load_agents(run_dir, env)
    before = torch.get_num_threads()
    if agents[0].config.threads is not None:
        torch.set_num_threads(agents[0].config.threads)
    try:
        return protocol.evaluate(run_dir, agents, env, preset, protocol.rollouts if rollouts is None else rollouts,
                                 seed, **{k: v for k, v in options.items() if v is not None})
    finally:
        torch.set_num_threads(before)
