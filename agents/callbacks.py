"""Callbacks of :meth:`SPMTPILCO.learn <spmt_rl.agents.SPMTPILCO.learn>`: progress, TensorBoard, checkpoints.

A callback is any callable ``callback(agent, event, info)``. ``learn`` calls it at these events:

============== ================================================================ ===========
event          ``info``                                                         may stop
============== ================================================================ ===========
learn_start    ``{"n_trials": n}``                                              no
model_fit      the trial's record so far (``nll``, ``model_fit_s``, ...)        yes
search_start   ``{"max_iter": m, "label": ...}`` (per L-BFGS search, restarts too) no
search_step    ``{"iteration": i, "max_iter": m, "objective": best so far}``    no
search_end     the search's result (``objective``, ``iterations``, ...)         no
policy_search  the trial's record so far                                        yes
rollout        the trial's full record (also appended to ``agent.history``)     yes
learn_end      ``{}``                                                           no
============== ================================================================ ===========

Returning ``False`` at an event marked "may stop" ends ``learn`` after that event. After a
``rollout`` event, ``agent.last_prediction`` holds the predicted state and cost distributions of the
trial's target (None after a random rollout).

The agent builds its own: :class:`ProgressCallback` (with ``progress=True``), and with a ``log_dir``
:class:`TensorBoardCallback` and :class:`CheckpointCallback`; user callbacks run after them.

TensorBoard tags, one step per trial: ``rollout/cost_sum``, ``rollout/predicted_cost_sum`` (and
``.../target_<i>``), ``rollout/target``, ``model/nll``, ``model/lengthscales/<output>/<input>``,
``model/noise/<output>``, ``policy/objective``, ``policy/lbfgs_iterations``, ``time/model_fit_s``,
``time/policy_search_s``, ``time/rollout_s``, ``targets/utility/<i>``, with restarts
``policy/restart_objective/<k>`` (search ``k``, 0 the first), the figure ``rollout/predicted_vs_incurred``
and, at trial 0, the text ``config``. With ``target_proposal``: ``targets/count``,
``targets/worst_candidate_cost_sum``, ``targets/proposed`` (the added target's first coordinate, in the
trials that add one) and the figure ``targets/predicted_cost_over_range`` (:func:`proposal_figure`).
"""

from __future__ import annotations

import os
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from spmt_rl.data import gp_input_names

__all__ = ["CheckpointCallback", "ProgressCallback", "TensorBoardCallback", "cost_figure", "log_trial",
           "proposal_figure"]


class ProgressCallback:
    """tqdm bars: one over the trials (elapsed time and the last trial's duration: trials grow with the
    data, so a rate-based estimate of the time left would mislead), one over the iterations of each
    L-BFGS search, labelled (``policy search``, ``restart 1/1``, ...).

    When stderr is not a terminal (a log file), bars are redrawn at most every ``log_interval`` seconds.
    """

    def __init__(self, log_interval: float = 30.0):
        self._trials = self._search = None
        self._last = 0.0
        self._interval = 0.1 if sys.stderr.isatty() else log_interval

    def __call__(self, agent, event: str, info: dict[str, Any]) -> None:
        from tqdm.auto import tqdm

        if event == "learn_start":
            n = info["n_trials"]
            self._trials = tqdm(total=n, desc="trials", initial=min(len(agent.rollouts), n), mininterval=self._interval,
                                bar_format="{desc}: {n_fmt}/{total_fmt} |{bar}| {elapsed} elapsed{postfix}")
            self._last = time.perf_counter()
        elif event == "search_start":
            self._search = tqdm(total=info["max_iter"], desc=info.get("label", "policy search"), leave=False,
                                mininterval=self._interval)
        elif event == "search_step" and self._search is not None:
            self._search.set_postfix(J=f"{info['objective']:.3f}", refresh=False)
            self._search.update(info["iteration"] - self._search.n)  # redraws at most every mininterval
        elif event == "search_end" and self._search is not None:
            self._search.close()
            self._search = None
        elif event == "rollout" and self._trials is not None:
            now = time.perf_counter()
            self._trials.set_postfix_str(f"last trial {now - self._last:.0f} s", refresh=False)
            self._last = now
            self._trials.update(1)
        elif event == "learn_end":
            for bar in (self._search, self._trials):
                if bar is not None:
                    bar.close()
            self._trials = self._search = None


class CheckpointCallback:
    """Writes the agent's checkpoint (atomically) after every trial, so that ``load`` + ``learn`` resumes."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)

    def __call__(self, agent, event: str, info: dict[str, Any]) -> None:
        if event == "rollout":
            agent.save(self.path)


class TensorBoardCallback:
    """Logs every trial to TensorBoard in ``log_dir`` (tags in the module docstring)."""

    def __init__(self, log_dir: str | os.PathLike):
        self.log_dir = Path(log_dir)
        self._writer = None

    def __call__(self, agent, event: str, info: dict[str, Any]) -> None:
        if event == "rollout":
            if self._writer is None:
                from torch.utils.tensorboard import SummaryWriter

                self.log_dir.mkdir(parents=True, exist_ok=True)
                # a resumed run redoes the trial after its checkpoint: hide what an interrupted run had
                # logged from that trial on, so no step appears twice
                purge = info["trial"] if info["trial"] > 0 else None
                self._writer = SummaryWriter(str(self.log_dir), purge_step=purge)
                if info["trial"] == 0:
                    rows = "\n".join(f"| {k} | `{v}` |" for k, v in asdict(agent.config).items())
                    self._writer.add_text("config", f"| option | value |\n|---|---|\n{rows}", 0)
            log_trial(self._writer, agent, info, agent.last_prediction)
        elif event == "learn_end" and self._writer is not None:
            self._writer.close()
            self._writer = None


def cost_figure(predicted: dict[str, np.ndarray], incurred: np.ndarray, dt: float, title: str = ""):
    """Predicted (mean +- 2 sd) against incurred cost per step; a matplotlib ``Figure``.

    Args:
        predicted: ``cost_mean`` and ``cost_var``, each `(H,)`.
        incurred: `(H',)` incurred costs after each step.
        dt: control period in s.
    """
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6, 3.5), dpi=100)
    ax = fig.subplots()
    mean = predicted["cost_mean"].reshape(-1)
    sd = np.sqrt(np.clip(predicted["cost_var"].reshape(-1), 0, None))
    t = dt * np.arange(1, len(mean) + 1)
    ax.fill_between(t, mean - 2 * sd, mean + 2 * sd, alpha=0.25, label="predicted ±2 sd")
    ax.plot(t, mean, label="predicted mean")
    ax.plot(dt * np.arange(1, len(incurred) + 1), incurred, "k.-", label="incurred")
    ax.set(xlabel="time [s]", ylabel="cost", ylim=(-0.05, 1.05), title=title)
    ax.legend(loc="lower left", fontsize=8)
    fig.tight_layout()
    return fig


def proposal_figure(rec: dict[str, Any], training_targets: np.ndarray, target_name: str = "target"):
    """The predicted expected cost sum of the policy over the candidate targets of one trial, the training
    targets' own predicted sums, and the target added (if any); a matplotlib ``Figure``.

    Args:
        rec: a trial's record with ``proposal_candidates`` `(m, T)`, ``proposal_cost_sums`` `(m,)`,
            ``predicted_cost_sums`` `(n,)` (the training targets after the proposal) and ``proposed_target``.
        training_targets: `(n, T)` the training targets after the proposal.
        target_name: the label of the first target coordinate (the one plotted).
    """
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6, 3.5), dpi=100)
    ax = fig.subplots()
    cand = np.asarray(rec["proposal_candidates"], dtype=np.float64)
    sums = np.asarray(rec["proposal_cost_sums"], dtype=np.float64)
    x = cand[:, 0]
    ax.plot(x, sums, "o-", ms=3, label="candidates")
    ax.plot(np.asarray(training_targets)[:, 0], rec["predicted_cost_sums"], "ks", ms=5, label="training targets")
    if rec.get("proposed_target") is not None:
        j = int(np.argmin(np.abs(cand - np.asarray(rec["proposed_target"])).max(-1)))
        ax.plot(x[j], sums[j], "r*", ms=14, label="added")
    ax.set(xlabel=target_name, ylabel="predicted cost sum", title=f"trial {rec['trial']}")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def log_trial(writer, agent, rec: dict[str, Any], predicted: dict[str, np.ndarray] | None) -> None:
    """Write one trial's record to TensorBoard (step = trial index)."""
    step = rec["trial"]
    scalars = {
        "rollout/cost_sum": rec.get("cost_sum"),
        "rollout/target": float(np.asarray(rec["target"]).reshape(-1)[0]),
        "rollout/predicted_cost_sum": rec.get("predicted_cost_sum"),
        "model/nll": rec.get("nll"),
        "model/predicted_cov_min_eig": rec.get("predicted_cov_min_eig"),
        "policy/objective": rec.get("policy_objective"),
        "policy/lbfgs_iterations": rec.get("policy_iterations"),
        "time/model_fit_s": rec.get("model_fit_s"),
        "time/policy_search_s": rec.get("policy_search_s"),
        "time/rollout_s": rec.get("rollout_s"),
    }
    for tag, value in scalars.items():
        if value is not None:
            writer.add_scalar(tag, float(value), step)
    for k, v in enumerate(rec.get("policy_restart_objectives") or ()):
        writer.add_scalar(f"policy/restart_objective/{k}", float(v), step)
    for k, v in enumerate(rec.get("policy_beam_objectives") or ()):
        writer.add_scalar(f"policy/beam_objective/{k}", float(v), step)
    if rec.get("utilities") is not None:
        for i, u in enumerate(rec["utilities"]):
            writer.add_scalar(f"targets/utility/{i}", float(u), step)
    if rec.get("proposal_cost_sums") is not None:
        writer.add_scalar("targets/count", float(rec["num_training_targets"]), step)
        writer.add_scalar("targets/worst_candidate_cost_sum", float(max(rec["proposal_cost_sums"])), step)
        if rec.get("proposed_target") is not None:
            writer.add_scalar("targets/proposed", float(rec["proposed_target"][0]), step)
        fig = proposal_figure(rec, agent.training_targets, agent.spec.target_names[0])
        writer.add_figure("targets/predicted_cost_over_range", fig, step, close=False)
    if agent.model.num_data:
        names = gp_input_names(agent.spec)
        ell, noise = agent.model.lengthscales.cpu().numpy(), agent.model.noise_var.cpu().numpy()
        for a, out in enumerate(agent.spec.state_names[i] for i in agent.spec.modelled_dims):
            writer.add_scalar(f"model/noise/{out}", float(noise[a]), step)
            for j, inp in enumerate(names):
                writer.add_scalar(f"model/lengthscales/{out}/{inp}", float(ell[a, j]), step)
    if predicted is not None:
        for i, v in enumerate(rec.get("predicted_cost_sums") or ()):
            writer.add_scalar(f"rollout/predicted_cost_sum/target_{i}", float(v), step)
        fig = cost_figure(predicted, agent.rollouts[-1]["costs"], agent.spec.dt,
                          title=f"trial {step}, target {rec['target']}")  # fmt: skip
        writer.add_figure("rollout/predicted_vs_incurred", fig, step, close=False)
