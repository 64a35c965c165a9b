"""Sweeps over experiments, seeds and any setting, with Hydra: ``spmt-rl sweep``.

Every preset of :data:`~spmt_rl.experiments.presets.PRESETS` is a Hydra structured config (the
:class:`~spmt_rl.experiments.presets.Preset` dataclass: the env, the agent's
:class:`~spmt_rl.agents.AgentConfig` and the trial budget) in the config group ``experiment``, so that any
field can be set from the command line::

    spmt-rl sweep -m experiment=cartpole-exp1,cartpole-exp2 seed='range(10)'
    spmt-rl sweep -m experiment=cartpole-exp1 seed=0,1 experiment.agent.num_basis=50,100
    spmt-rl sweep experiment=cartpole-exp1 seed=3 experiment.trials=10     # one job, no -m

Each job trains its run (resuming from the run's checkpoint), evaluates it by its experiment's protocol
and writes ``job.json`` (:func:`~spmt_rl.experiments.runs.train_and_evaluate`). Run directories are named
by the job's choices, ``<sweep dir>/<experiment>[-<other overrides>]-seed<S>`` (``hydra.sweep.dir``,
default ``runs/sweep``; the evaluation settings are left out of the name), so a sweep started again
finds its runs: a finished one is skipped, an interrupted one resumes from its last trial. Hydra keeps
each job's composed config in ``<run>/.hydra/config.yaml``.

Launchers: by default the jobs run in parallel local processes (Hydra's joblib launcher, as many at once as
there are cores; ``hydra.launcher.n_jobs=N`` to change), each with one torch thread and the search in its
own process (``experiment.agent.threads=1``, ``experiment.agent.search_workers=1``). On a Slurm cluster::

    spmt-rl sweep -m hydra/launcher=submitit_slurm hydra.launcher.partition=cpu \\
        hydra.launcher.timeout_min=240 hydra.launcher.cpus_per_task=1 hydra.launcher.max_num_timeout=3 \\
        experiment=cartpole-exp1,cartpole-exp2,cartpole-exp3 seed='range(10)'

A job that Slurm preempts, or that reaches its time limit (up to ``max_num_timeout`` times), is requeued by
submitit and resumes from its checkpoint. ``hydra/launcher=submitit_local`` runs the same path locally.
Then ``spmt-rl report runs/sweep`` pools the runs by configuration.

Needs the ``sweep`` extra (``pip install 'spmt-rl[sweep]'``: hydra-core, hydra-joblib-launcher,
hydra-submitit-launcher).
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path

from .presets import PRESETS

__all__ = ["DEFAULT_SWEEP_DIR", "main", "register_configs"]

log = logging.getLogger("spmt_rl")

DEFAULT_SWEEP_DIR = "runs/sweep"
_CONFIG_NAME = "spmt_rl_sweep"

# A run's name: the chosen experiment, the job's other overrides (Hydra's override_dirname without the
# keys below: the experiment and the seed are named apart, and how a run is evaluated does not change it),
# the seed.
_NOT_IN_THE_NAME = ("experiment", "seed", "rollouts", "generalisation", "generalisation_rollouts", "progress")
_RUN_NAME = "${hydra:runtime.choices.experiment}${spmt_rl_tag:${hydra.job.override_dirname}}-seed${seed}"


def _tag(overrides: str) -> str:
    return f"-{overrides}" if overrides else ""


def _register_resolver() -> None:
    """The ``spmt_rl_tag`` resolver of :data:`_RUN_NAME`, registered when this module is imported: a job's
    process (a joblib or submitit worker) resolves its run directory after importing the job function."""
    try:
        from omegaconf import OmegaConf
    except ImportError:  # without the sweep extra this module only reports that it is missing
        return
    OmegaConf.register_new_resolver("spmt_rl_tag", _tag, replace=True)


_register_resolver()


def register_configs() -> None:
    """Store the presets (group ``experiment``) and the sweep's primary config in Hydra's ConfigStore."""
    from hydra.core.config_store import ConfigStore
    from omegaconf import OmegaConf

    cs = ConfigStore.instance()
    for name, preset in PRESETS.items():
        node = OmegaConf.structured(preset)
        OmegaConf.set_readonly(node, False)  # a frozen dataclass, but its fields are there to be set
        cs.store(group="experiment", name=name, node=node)
    cs.store(name=_CONFIG_NAME, node={
        "defaults": [{"experiment": "cartpole-exp1"}, {"override hydra/launcher": "joblib"}, "_self_"],
        "seed": 0,
        "rollouts": None,  # test rollouts per training target (arm: per block); None: the protocol's default
        "generalisation": True,  # cart-pole: the paper's protocol (31 test targets, results.json, figures)
        "generalisation_rollouts": None,  # cart-pole: rollouts per test target; None: the protocol's (100)
        "progress": False,
        # one process of one thread per job: the launcher runs as many jobs at once as there are cores
        "experiment": {"agent": {"threads": 1, "search_workers": 1}},
        "hydra": {
            "job": {"name": "sweep", "chdir": False,
                    "config": {"override_dirname": {"exclude_keys": list(_NOT_IN_THE_NAME)}}},
            "run": {"dir": "runs/" + _RUN_NAME},
            "sweep": {"dir": DEFAULT_SWEEP_DIR, "subdir": _RUN_NAME},
        },
    })  # fmt: skip


def _job(cfg) -> dict:
    """One job: the composed config ``cfg`` trained and evaluated in Hydra's output directory."""
    from hydra.core.hydra_config import HydraConfig
    from omegaconf import OmegaConf

    from .runs import train_and_evaluate

    hc = HydraConfig.get()
    name = hc.runtime.choices["experiment"]
    run_dir = Path(hc.runtime.output_dir)
    preset = OmegaConf.to_object(cfg.experiment)
    log.info("job: %s, seed %d, in %s", name, cfg.seed, run_dir)
    try:
        job = train_and_evaluate(name, run_dir, seed=cfg.seed, config=preset, rollouts=cfg.rollouts,
                                 generalisation=cfg.generalisation, progress=cfg.progress,
                                 generalisation_rollouts=cfg.generalisation_rollouts)  # fmt: skip
    except Exception:
        # Hydra holds a job's exception until the whole sweep has ended; say it now, in the job's own log
        log.exception("job %s failed (the sweep goes on with the other jobs; its checkpoint, if any, holds the "
                      "last finished trial)", run_dir.name)
        raise
    log.info("job %s: %s (%d trials)", run_dir.name, job["status"], job["trials"])
    return job


def main(argv: list[str] | None = None) -> int:
    """Run the sweep (Hydra's command line: overrides, ``-m``, ``--help``, ``--cfg job``); 2 without Hydra."""
    try:
        import hydra
    except ImportError:
        sys.stderr.write("spmt-rl sweep needs Hydra: pip install 'spmt-rl[sweep]'\n")
        return 2
    register_configs()
    app = hydra.main(version_base=None, config_name=_CONFIG_NAME)(_job)
    old = sys.argv
    sys.argv = [old[0] if argv is None else "spmt-rl sweep", *(old[1:] if argv is None else argv)]
    try:
        app()
    finally:
        sys.argv = old
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
