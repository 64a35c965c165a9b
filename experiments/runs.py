"""Run directories: train (or resume) a preset, and evaluate the result by its experiment's protocol.

A run directory holds ``preset.json`` (the preset and the overrides it was started with),
``checkpoint.pt`` (written after every trial), TensorBoard event files and, after ``evaluate``,
``evaluation.json``, ``results.json`` and ``figures/``. A preset with independent controllers keeps
one sub-directory per training target, ``target<tau>``. ``train`` on an existing run directory
resumes it with its saved configuration.
"""

from __future__ import annotations

import json
import logging
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np

from spmt_rl.agents import SPMTPILCO
from spmt_rl.agents.spmt_pilco import check_config

from .presets import PRESETS, Preset, make_env

__all__ = ["evaluate", "load_agents", "read_preset", "train"]

log = logging.getLogger(__name__)


def _preset(name: str) -> Preset:
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}")
    return PRESETS[name]


def train(preset: str, run_dir: Path, trials: int | None = None, seed: int = 0, progress: bool = True,
          **overrides) -> SPMTPILCO:
    """Train (or resume) ``preset`` in ``run_dir``.

    Args:
        preset: a name of :data:`~spmt_rl.experiments.presets.PRESETS`.
        run_dir: the run directory (created if needed).
        trials: total trials (default: the preset's), per controller for independent presets.
        seed: the run's seed.
        progress: show progress bars.
        overrides: :class:`~spmt_rl.agents.AgentConfig` fields that replace the preset's (new runs only:
            a resumed run keeps the configuration saved in its checkpoint).

    Returns:
        The agent (the last one for independent presets, whose agents live in ``run_dir/target<tau>``).

    Raises:
        ValueError: an unknown preset or setting, a setting out of range (checked before anything is
            written), or ``run_dir`` holds a run of another preset, seed or overrides.
    """
    p = _preset(preset)
    run_dir = Path(run_dir)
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
    """Write ``preset.json`` for a new run; for an existing one, refuse another preset, seed or overrides."""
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


#: Test rollouts per training target (arm: per block), at the paper's test targets, and the test seed.
EVAL_ROLLOUTS, GENERALISATION_ROLLOUTS, EVAL_SEED = 10, 100, 12345


def evaluate(run_dir: Path, rollouts: int = EVAL_ROLLOUTS, seed: int = EVAL_SEED, generalisation: bool = False,
             generalisation_rollouts: int = GENERALISATION_ROLLOUTS) -> dict[str, Any]:
    """Evaluate a run by its experiment's protocol.

    The cart-pole: ``rollouts`` rollouts at each training target into ``evaluation.json``; with
    ``generalisation`` also the paper's protocol (:func:`spmt_rl.experiments.cartpole.evaluate_cartpole`).
    The arm: ``rollouts`` rollouts at every block (:func:`spmt_rl.experiments.arm.evaluate_arm`).
    """
    run_dir = Path(run_dir)
    preset = read_preset(run_dir)
    env_kwargs = preset.get("env_kwargs") or {}
    env = make_env(preset["env_id"], **env_kwargs)
    agents = load_agents(run_dir, env)
    if preset["env_id"] == "SPMTLynxArm-v0":
        from .arm import evaluate_arm

        return evaluate_arm(run_dir, agents[0], env, preset["name"], rollouts, seed)
    from .cartpole import evaluate_cartpole

    return evaluate_cartpole(run_dir, agents, preset["name"], rollouts, seed, generalisation,
                             generalisation_rollouts, env_kwargs)  # fmt: skip
