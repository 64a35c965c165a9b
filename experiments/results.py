"""The one writer of a run's test results: ``results.json``, ``figures/`` and TensorBoard ``eval/...``.

Every protocol (cart-pole, arm) hands over its own numbers; the writer adds what every run shares
(:func:`run_summary`), stores the figures as PNG files and in the run's TensorBoard log, and gives the run
one entry in TensorBoard's HParams dashboard (its configuration and final numbers, :func:`write_hparams`).
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["HPARAMS_DIR", "Artifact", "run_summary", "save_figure", "se95", "text_table", "write_hparams",
           "write_results"]

log = logging.getLogger(__name__)

#: The sub-directory of a run that holds its HParams entry (one per run: rewritten on re-evaluation).
HPARAMS_DIR = "hparams"

#: ``(file stem, TensorBoard tag, matplotlib Figure or (H, W, 3) uint8 RGB image)``
Artifact = tuple[str, str, Any]


def se95(x, axis: int = 0) -> np.ndarray:
    """95 % standard error of the mean along ``axis``: ``1.96 sd / sqrt(n)`` (zeros when ``n < 2``)."""
    x = np.asarray(x, dtype=np.float64)
    n = x.shape[axis]
    if n < 2:
        return np.zeros(np.delete(x.shape, axis))
    return 1.96 * x.std(axis, ddof=1) / np.sqrt(n)


def recorded_config(config) -> dict[str, Any]:
    """The agent settings a ``results.json`` records: all of ``config`` but the seed and the training
    targets (recorded on their own) and the free-form ``extra`` notes."""
    return {k: v for k, v in asdict(config).items() if k not in ("seed", "training_targets", "extra")}


def run_summary(run_dir: Path, agents: Sequence, preset: str | None) -> dict[str, Any]:
    """What every run's ``results.json`` starts with.

    Args:
        run_dir: the run directory (its name names the run).
        agents: the run's agents (one, or one per training target for independent controllers).
        preset: the preset's name (None for a run not made from a preset).

    Returns:
        ``name``, ``preset``, ``seed`` (the run's), ``config`` (the first agent's settings without the
        seed and targets), ``trials`` and ``experience_s`` (summed over agents), ``training_targets``
        `(n, T)`, ``target_cov`` and ``wall_time_s`` (model fit, policy search, rollouts).
    """
    agent = agents[0]
    hist = [h for a in agents for h in a.history]
    # independent controllers of a run with seed s have the seeds s * n + i (Preset.independent)
    seed = agent.config.seed // len(agents)
    return {
        "name": Path(run_dir).name,
        "preset": preset,
        "seed": seed,
        "config": recorded_config(agent.config),
        "trials": sum(len(a.rollouts) for a in agents),
        "experience_s": float(sum(len(r["states"]) for a in agents for r in a.rollouts) * agent.spec.dt),
        "training_targets": np.concatenate([a.training_targets for a in agents]).tolist(),
        "target_cov": agent.config.target_cov,
        "wall_time_s": {k: float(sum(h.get(f"{k}_s", 0.0) for h in hist))
                        for k in ("model_fit", "policy_search", "rollout")},
    }  # fmt: skip


def write_results(run_dir: Path, results: dict[str, Any], artifacts: Sequence[Artifact] = (), step: int = 0) -> Path:
    """Write ``results.json``, each artifact to ``figures/<stem>.png`` and to TensorBoard as ``<tag>``.

    Args:
        run_dir: the run directory.
        results: JSON-serialisable results.
        artifacts: figures and images, see :data:`Artifact`.
        step: the TensorBoard step (the run's trial count).

    Returns:
        The path of ``results.json``.
    """
    import cv2
    from torch.utils.tensorboard import SummaryWriter

    run_dir = Path(run_dir)
    figs = run_dir / "figures"
    figs.mkdir(parents=True, exist_ok=True)
    with SummaryWriter(str(run_dir)) as w:
        for stem, tag, obj in artifacts:
            if isinstance(obj, np.ndarray):
                cv2.imwrite(str(figs / f"{stem}.png"), cv2.cvtColor(obj, cv2.COLOR_RGB2BGR))
                w.add_image(tag, obj, step, dataformats="HWC")
            else:
                obj.savefig(figs / f"{stem}.png")
                w.add_figure(tag, obj, step)
    path = run_dir / "results.json"
    path.write_text(json.dumps(results, indent=2))
    write_hparams(run_dir, results)
    return path


def _hparam(value):
    """A value the HParams plugin takes (bool, int, float, str); lists and None as their JSON text."""
    return value if isinstance(value, bool | int | float | str) else json.dumps(value)


def write_hparams(run_dir: Path, results: dict[str, Any]) -> None:
    """The run's entry in TensorBoard's HParams dashboard, in ``run_dir/hparams`` (replacing an older one).

    Hyperparameters: ``preset``, ``seed``, ``trials`` and every field of ``results["config"]``; metrics:
    the other top-level numbers of ``results``, as ``hparams/<key>``. ``tensorboard --logdir`` over a sweep's
    directory then compares its runs in one table.
    """
    from torch.utils.tensorboard import SummaryWriter
    from torch.utils.tensorboard.summary import hparams as hparams_summaries

    hp_dir = Path(run_dir) / HPARAMS_DIR
    for old in hp_dir.glob("events.out.tfevents.*"):
        old.unlink()
    hparams = {k: _hparam(results.get(k)) for k in ("preset", "seed", "trials")}
    hparams.update({k: _hparam(v) for k, v in (results.get("config") or {}).items()})
    skip = {"seed", "trials"}
    metrics = {f"hparams/{k}": float(v) for k, v in results.items()
               if k not in skip and isinstance(v, int | float) and not isinstance(v, bool)}  # fmt: skip
    step = int(results.get("trials") or 0)
    with SummaryWriter(str(hp_dir)) as w:  # what SummaryWriter.add_hparams writes, without its timestamped sub-run
        for summary in hparams_summaries(hparams, metrics):
            w.file_writer.add_summary(summary, step)
        for k, v in metrics.items():
            w.add_scalar(k, v, step)


def text_table(header: Sequence[str], lines: Sequence[Sequence[str]]) -> str:
    """Columns under a header and a rule: the first left-aligned, the others right-aligned."""
    widths = [max(len(h), *(len(line[j]) for line in lines)) if lines else len(h) for j, h in enumerate(header)]

    def join(cells) -> str:
        return "  ".join(
            c.ljust(w) if j == 0 else c.rjust(w) for j, (c, w) in enumerate(zip(cells, widths, strict=True))
        )

    return "\n".join([join(header), join(["-" * w for w in widths])] + [join(line) for line in lines])


def save_figure(fig, path: Path) -> None:
    """Save a report's matplotlib ``fig`` as ``path`` (PNG), its folder made where needed, and log where."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    log.info("figure: %s", path)
