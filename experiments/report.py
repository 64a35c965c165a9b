"""The cart-pole results beside the paper's numbers: one row per run, and runs pooled over seeds.

Runs are grouped into experiments by their preset and every agent setting that differs from the preset's
(seeds excluded), so runs of one preset made with different settings are different experiments.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import MISSING, asdict, fields
from typing import Any

import numpy as np

from spmt_rl.agents import AgentConfig

from .results import text_table

__all__ = ["CRITERIA", "PAPER", "POOLED", "aggregate_seeds", "covered_mask", "judged_over", "report_table"]

#: Expected and incurred cost per step at ``tau = -0.5`` m from the captions of Figure 4 of the paper.
PAPER = {"exp1": (0.2399, 0.2380), "exp2": (0.2337, 0.2305), "exp3": (0.1598, 0.1419)}


def _paper_key(name: str) -> str | None:
    n = name.lower()
    n = n[len("cartpole-") :] if n.startswith("cartpole-") else n
    return next((k for k in PAPER if n.startswith(k)), None)


#: The scalar results of one run that :func:`aggregate_seeds` pools over seeds.
POOLED = ("expected_at_-0.5", "incurred_at_-0.5", "mean_cost_covered", "mean_cost_between", "max_cost_covered")

#: The paper's cart-pole criteria, per seed: ``(name, result key, largest value that meets it)``. Exp. 1's
#: claim is a cost per step of at most about 0.3 at every test target the training targets' ``Xi`` covers.
CRITERIA = (("every covered target <= 0.3", "max_cost_covered", 0.3),
            ("covered mean <= 0.3", "mean_cost_covered", 0.3))


#: Agent settings compared apart (:func:`_group_key`): the seed never splits an experiment, ``extra`` is free-form
#: notes, and the rest are compared by value below.
_SETTINGS_OF_THE_PRESET = ("training_targets", "target_cov", "seed", "horizon", "policy", "extra")


def _differs(a, b) -> bool:
    """Whether two settings differ: numbers and nested lists of numbers by value (to 1e-12), others by ``==``."""
    if a is None or b is None:
        return (a is None) != (b is None)
    try:
        x, y = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    except (TypeError, ValueError):
        return a != b
    return x.shape != y.shape or not np.allclose(x, y, rtol=1e-12, atol=0)


def _group_key(row: dict[str, Any]) -> str:
    """The experiment a run belongs to: its preset plus every agent setting that differs from that preset's
    (from the agent's defaults for a name that is not a preset); seeds excluded.

    Runs of one preset made with different settings (e.g. ``--policy-restarts``, or a sweep's one process
    per job) are different experiments. That includes the policy, ``Xi``, a horizon the preset sets and the
    training targets (the run's ``training_targets``; with ``target_proposal``, a list that starts with the
    preset's and grew is the preset's).
    """
    from .presets import PRESETS

    name = str(row.get("preset") or row.get("name", ""))
    config = row.get("config") or {}
    preset = PRESETS.get(name)
    if preset is not None:
        base = asdict(preset.agent)
    else:
        base = {f.name: f.default for f in fields(AgentConfig) if f.default is not MISSING}
    off = {k: v for k, v in config.items() if k not in _SETTINGS_OF_THE_PRESET and base.get(k, None) != v}
    # A setting a run does not record did not exist when it ran, so the run had the agent's default for it
    # (a new setting's default is the behaviour before it); that differs from a preset that now sets it.
    if config:
        for f in fields(AgentConfig):
            if f.name not in config and f.name not in _SETTINGS_OF_THE_PRESET and f.default is not MISSING \
                    and f.name in base and _differs(base[f.name], f.default):
                off[f.name] = f.default
    for k in ("policy", "target_cov"):
        if k in config and k in base and base[k] is not None and _differs(config[k], base[k]):
            off[k] = config[k]
    if preset is not None and preset.agent.horizon is not None and "horizon" in config \
            and _differs(config["horizon"], preset.agent.horizon):
        off["horizon"] = config["horizon"]
    targets = row.get("training_targets")
    if preset is not None and targets is not None:
        given = np.asarray(preset.agent.training_targets, dtype=np.float64)
        run = np.asarray(targets, dtype=np.float64).reshape(len(targets), -1)  # (n,) for T = 1 reads as (n, 1)
        proposing = config.get("target_proposal", base.get("target_proposal")) is not None
        grown = proposing and len(run) > len(given)
        if _differs(run[: len(given)] if grown else run, given):
            off["training_targets"] = targets
    return name + "".join(f" {k}={v}" for k, v in sorted(off.items()))


def covered_mask(targets: Sequence[float] | np.ndarray, covered: float = 1.2) -> np.ndarray:
    """Which test targets `(T,)` lie in the judged range ``[-covered, covered]`` (edges included): `(T,)` bool."""
    return np.abs(np.asarray(targets, dtype=np.float64).reshape(-1)) <= covered + 1e-9


def judged_over(row: dict[str, Any], covered: float) -> dict[str, Any]:
    """A run's ``results.json`` judged over ``|tau| <= covered`` instead of the range its preset judges it over.

    ``covered``, ``mean_cost_covered`` and ``max_cost_covered`` are recomputed from the run's cost per step at
    each test target (``generalisation``), as the evaluation computes them; every other number is the run's.
    This compares experiments over one range, e.g. Exp. 1 (judged over 1.2 m) against the auto mode (1.5 m).

    Args:
        row: a ``results.json`` dict with ``generalisation`` (``targets`` `(T,)`, ``mean_cost_per_step`` `(T,)`).
        covered: half-width of the judged range in m, > 0.

    Returns:
        A new dict; ``row`` is not changed.

    Raises:
        ValueError: the run has no per-target costs (evaluated without ``--generalisation``), or no test target
            lies in the range.
    """
    if isinstance(covered, bool) or not isinstance(covered, int | float | np.integer | np.floating):
        raise TypeError(f"covered must be a positive number (m), got {covered!r} of type {type(covered).__name__}")
    if not 0 < covered < np.inf:
        raise ValueError(f"covered must be a positive number (m), got {covered!r}")
    name = row.get("name", "a run")
    gen = row.get("generalisation")
    if gen is None:
        raise ValueError(f"{name} has no cost per test target to judge over |tau| <= {covered:g}: evaluate it "
                         f"with --generalisation")
    cost = np.asarray(gen["mean_cost_per_step"], dtype=np.float64)
    mask = covered_mask(gen["targets"], covered)
    if not mask.any():
        raise ValueError(f"{name}: no test target lies in |tau| <= {covered:g}")
    return {**row, "covered": covered, "mean_cost_covered": float(cost[mask].mean()),
            "max_cost_covered": float(cost[mask].max())}


def aggregate_seeds(rows: Sequence[dict[str, Any]], covered: float = 1.2) -> list[dict[str, Any]]:
    """Pool runs of the same experiment (same preset and agent settings, different seeds).

    Args:
        rows: ``results.json`` dicts (as written by ``spmt-rl evaluate --generalisation``): ``preset``,
            ``config`` (the agent's settings; runs whose settings differ are different experiments),
            ``seed``, the floats of :data:`POOLED` and optionally ``generalisation`` with ``targets``
            `(T,)` and ``mean_cost_per_step`` `(T,)`.
        covered: half-width of the test-target range the paper's claim is about (``|tau| <= covered``), for
            runs that do not record their own (``covered`` in ``results.json``, from the preset).

    Returns:
        One dict per experiment, in first-seen order: ``group``, ``seeds`` (ascending; every per-seed list
        follows it), ``n``; for each key of :data:`POOLED` the ``mean``, ``min`` and ``max`` over seeds
        (``{key}_mean`` ...; None where a run lacks it); ``meets``: for each of :data:`CRITERIA` the number of
        seeds that meet it (None where a run lacks the number); and, where every run has the same test targets,
        ``targets`` `(T,)`, ``seed_curves`` `(n, T)` (each seed's mean cost per step per test target),
        ``seed_mean_curve`` `(T,)` (their average over seeds), ``training_targets`` (of the first run) and
        ``max_seed_mean_covered`` (its maximum over ``|tau| <= covered``: the number the paper's "<= 0.3 at
        every covered target" is about) with ``worst_covered_target``, the first test target where it is
        reached; where every run has Figure 4's curves (``curves_at_-0.5``) of one horizon,
        ``expected_curves_at_-0.5`` and ``incurred_curves_at_-0.5`` `(n, H)` (each seed's predicted and incurred
        cost per step at ``tau = -0.5``) and ``dt``.

    Raises:
        ValueError: two runs of one experiment share a seed (a run given twice).
    """
    groups: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault(_group_key(r), []).append(r)
    out = []
    for key, runs in groups.items():
        runs = sorted(runs, key=lambda r: (r.get("seed") is None, r.get("seed") or 0))  # seeds in order
        seeds = [r.get("seed") for r in runs]
        if len(set(seeds)) != len(seeds):
            raise ValueError(f"experiment {key!r} lists seed(s) more than once: {seeds}")
        agg: dict[str, Any] = {"group": key, "seeds": seeds, "n": len(runs),
                               "training_targets": runs[0].get("training_targets")}
        for k in POOLED:
            vals = [r.get(k) for r in runs]
            ok = all(v is not None for v in vals)
            a = np.asarray(vals, dtype=np.float64) if ok else None
            agg[f"{k}_mean"] = float(a.mean()) if ok else None
            agg[f"{k}_min"] = float(a.min()) if ok else None
            agg[f"{k}_max"] = float(a.max()) if ok else None
        agg["meets"] = {}
        for label, k, limit in CRITERIA:
            vals = [r.get(k) for r in runs]
            agg["meets"][label] = sum(v <= limit for v in vals) if all(v is not None for v in vals) else None
        gens = [r.get("generalisation") for r in runs]
        if all(g is not None for g in gens):
            tts = [np.asarray(g["targets"], dtype=np.float64) for g in gens]
            if all(t.shape == tts[0].shape and np.allclose(t, tts[0]) for t in tts):
                curves = np.asarray([g["mean_cost_per_step"] for g in gens], dtype=np.float64)  # (n, T)
                curve = curves.mean(0)
                ranges = {r.get("covered", covered) for r in runs}
                if len(ranges) > 1:
                    raise ValueError(f"experiment {key!r} mixes judged ranges {sorted(ranges)}")
                agg["covered"] = ranges.pop()
                inside = covered_mask(tts[0], agg["covered"])
                agg["targets"] = tts[0].tolist()
                agg["seed_curves"] = curves.tolist()
                agg["seed_mean_curve"] = curve.tolist()
                worst = np.flatnonzero(inside)[np.argmax(curve[inside])] if inside.any() else None
                agg["max_seed_mean_covered"] = None if worst is None else float(curve[worst])
                agg["worst_covered_target"] = None if worst is None else float(tts[0][worst])
        fours = [r.get("curves_at_-0.5") for r in runs]
        if all(f is not None for f in fours) and len({len(f["expected_cost"]) for f in fours}) == 1:
            agg["expected_curves_at_-0.5"] = [f["expected_cost"] for f in fours]
            agg["incurred_curves_at_-0.5"] = [f["incurred_cost"] for f in fours]
            agg["dt"] = fours[0]["dt"]
        out.append(agg)
    return out


def report_table(rows: Sequence[dict[str, Any]]) -> str:
    """A plain-text table of the results, with the paper's Figure 4 numbers (:data:`PAPER`) beside them.

    Args:
        rows: dicts with ``name`` and the floats ``expected_at_-0.5``, ``incurred_at_-0.5``,
            ``mean_cost_covered`` and ``mean_cost_between`` (missing or None: ``-``). A row whose
            ``preset`` (else ``name``) starts with ``exp1``/``exp2``/``exp3`` (optionally after
            ``cartpole-``) gets the paper's values.

    Returns:
        The table, one line per row under a header; then, where rows carry a ``seed``, a second table
        with one line per experiment pooled over its seeds (:func:`aggregate_seeds`): mean and
        ``[min, max]`` over seeds, and the worst covered test target of the seed-averaged curve.
    """

    def fmt(x) -> str:
        return "-" if x is None else f"{float(x):.4f}"

    header = ("name", "expected@-0.5", "paper", "incurred@-0.5", "paper", "covered", "between")
    lines = []
    for r in rows:
        key = _paper_key(str(r.get("preset") or r.get("name", "")))
        pe, pi = PAPER[key] if key else (None, None)
        lines.append((
            str(r.get("name", "")), fmt(r.get("expected_at_-0.5")), fmt(pe), fmt(r.get("incurred_at_-0.5")),
            fmt(pi), fmt(r.get("mean_cost_covered")), fmt(r.get("mean_cost_between")),
        ))  # fmt: skip
    out = [text_table(header, lines)]
    out.append("paper: Deisenroth & Fox, Fig. 4 captions (expected / incurred cost per step at tau = -0.5 m)")
    seeded = [r for r in rows if r.get("seed") is not None]
    if seeded:
        out += ["", _pooled_table(aggregate_seeds(seeded))]
    return "\n".join(out)


def _pooled_table(groups: Sequence[dict[str, Any]]) -> str:
    def span(g, k) -> str:
        if g[f"{k}_mean"] is None:
            return "-"
        return f"{g[f'{k}_mean']:.4f} [{g[f'{k}_min']:.4f}, {g[f'{k}_max']:.4f}]"

    def meets(g, label) -> str:
        k = g.get("meets", {}).get(label)
        return "-" if k is None else f"{k}/{g['n']}"

    header = ("experiment", "seeds", "n", "|tau| <=", "covered", "worst covered target", "between",
              "incurred@-0.5", *(label for label, _, _ in CRITERIA))
    lines = [
        (g["group"], ",".join(str(s) for s in g["seeds"]), str(g["n"]), f"{g.get('covered', 1.2):g}",
         span(g, "mean_cost_covered"),
         "-" if g.get("max_seed_mean_covered") is None
         else f"{g['max_seed_mean_covered']:.4f} (at {g['worst_covered_target']:+g})",
         span(g, "mean_cost_between"), span(g, "incurred_at_-0.5"), *(meets(g, label) for label, _, _ in CRITERIA))
        for g in groups
    ]  # fmt: skip
    out = [text_table(header, lines)]
    out.append(
        "pooled over seeds: mean [min, max]; covered: the test targets with |tau| up to the judged range in "
        "the column before (m; the paper's 1.2 unless the preset sets another); worst covered target: the largest "
        "cost per step there of the seed-averaged curve, and where (the paper's claim: <= 0.3); the last columns: "
        "seeds that meet each criterion"
    )
    return "\n".join(out)
