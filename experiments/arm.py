"""The block-stacking test protocol of paper section 5.2 (Figure 6) on ``SPMTLynxArm-v0``.

Block ``j`` (2..6) is stacked on a tower of ``j - 1`` blocks; its goal is ``b`` above the tower's top,
``(tower_x, tower_y, (j - 1/2) b)`` (:func:`~spmt_rl.experiments.presets.block_goal`). Training uses
blocks 2, 4 and 5 only; the test rolls the learned policy out 10 times for every block 2..6 (3 is
interpolation, 6 extrapolation) and reports

* the distance of the block to its goal after every control step (mean and 95 % standard error),
  both as the camera-based tracker sees it and from the simulator's ground truth;
* the final distance (at 5 s, just before the release);
* the successful stacks: after the release the block rests on the intact tower, within ``b / 2`` of
  its axis and ``b / 4`` of the goal height (``info["stacked"]`` of the environment).

The tower test (:func:`tower_test`, for policies trained on several blocks) builds whole towers with the
one policy: on the base block it places blocks 2 to 6 one after another in one scene, each released and
settled before the next starts in the gripper (the env's ``continue_tower`` reset), until a block fails
to stack. A tower is complete when all five stack.

:func:`evaluate_arm` writes ``results.json``, ``figures/distance.png`` and
``figures/true_distance.png`` (the Figure 6 analog) and, with the tower test, ``figures/tower_filmstrip.png``
(the scene after each placement of the first tower), and the same to
TensorBoard (``eval/distance``, ``eval/true_distance``, ``eval/tower_filmstrip``).

:func:`affine_extrapolation` measures what any policy of the paper's class can reach at the test
blocks: with ideal servos the held block comes to rest at ``FK(u)``, and at a fixed point ``x = tau``
the affine policy commands ``u = sin(A1 tau + b)``, a sine of an affine function of the goal height. It
fits that family exactly to the training blocks (many starts; every exact fit is one policy that an
ideal learner could end with) and reports the resulting errors at every block.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from spmt_rl.envs import lynx_kinematics as kin
from spmt_rl.rollout import rollout

from .generic import agent_policy
from .presets import TEST_BLOCKS, TOWER_XY, TRAIN_BLOCKS, block_goal
from .protocols import Protocol, register_protocol
from .results import run_summary, save_figure, se95, write_results

__all__ = ["affine_extrapolation", "arm_report", "block_of", "distance_figure", "evaluate_arm", "pooled_arm_figure",
           "tower_test"]

log = logging.getLogger(__name__)


def affine_extrapolation(train_blocks=TRAIN_BLOCKS, test_blocks=TEST_BLOCKS, tower_xy=TOWER_XY,
                         starts: int = 100, seed: int = 0, tol: float = 1e-5) -> tuple[np.ndarray, np.ndarray]:
    """Errors at ``test_blocks`` of every exact fit of ``u = sin(a z + c)`` (the affine policy's command at
    its fixed point ``x = tau``, ``z`` the goal height) to the goals of ``train_blocks``, with ideal servos.

    Needs scipy (``least_squares``; in the ``dev`` extra).

    Args:
        train_blocks, test_blocks: block numbers (>= 2).
        tower_xy: the tower's position (m).
        starts: random starts of the fit (slopes ``N(0, 5)``, pre-squash offsets ``U(-1.2, 1.2)``).
        seed: seed of those starts.
        tol: a fit counts as exact when every training goal is met within ``tol`` m.

    Returns:
        ``errors``: `(n_fits, len(test_blocks))` distances (m) of ``FK(u)`` from the test goals, one row per
        exact fit; ``params``: `(n_fits, 8)` the fits' ``(a, c)`` (the command is ``sin(a z + c)``).
    """
    from scipy.optimize import least_squares

    goals = {j: np.array(block_goal(j, tower_xy)) for j in set(train_blocks) | set(test_blocks)}

    def command(p, z):
        return np.sin(p[:4] * z + p[4:])

    def rest(p, j):
        return kin.forward_kinematics(kin.action_to_angles(command(p, goals[j][2])))

    def residual(p):
        return np.concatenate([rest(p, j) - goals[j] for j in train_blocks])

    rng = np.random.default_rng(seed)
    base = np.arcsin(np.clip(kin.angles_to_action(np.array([np.arctan2(tower_xy[1], tower_xy[0]), 0, 0, 0]))[0], -1, 1))
    fits, params = [], []
    for _ in range(starts):
        p0 = np.concatenate([rng.normal(0.0, 5.0, 4), rng.uniform(-1.2, 1.2, 4)])
        p0[0], p0[4] = 0.0, base  # the base angle does not change with the height
        sol = least_squares(residual, p0)
        if np.abs(sol.fun).max() < tol:
            fits.append([np.linalg.norm(rest(sol.x, j) - goals[j]) for j in test_blocks])
            params.append(sol.x)
    return np.array(fits).reshape(-1, len(test_blocks)), np.array(params).reshape(-1, 8)


def distance_figure(t: np.ndarray, per_block: dict[str, dict], key: str, title: str):
    """Mean distance (with 95 % standard-error bands) against time, one line per block."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.5, 3.8), dpi=100)
    ax = fig.subplots()
    for name, r in per_block.items():
        m, se = np.asarray(r[f"{key}_mean"]), np.asarray(r[f"{key}_se95"])
        style = "-" if r["trained"] else "--"
        ax.plot(t, m, style, marker="o", ms=3, label=f"{name}{'' if r['trained'] else ' (unseen)'}")
        ax.fill_between(t, m - se, m + se, alpha=0.2)
    ax.set(xlabel="time [s]", ylabel="distance to target [m]", title=title, ylim=(0, None))
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def _pool(rows: Sequence[dict]) -> dict[str, list[dict]]:
    """Arm runs' ``results.json`` grouped by experiment (preset and settings, seeds apart), in first-seen order."""
    from .report import _group_key

    groups: dict[str, list[dict]] = {}
    for r in rows:
        groups.setdefault(_group_key(r), []).append(r)
    return groups


def arm_report(rows: Sequence[dict]) -> str:
    """A Markdown table of arm runs pooled over seeds: per block the seed-averaged mean final distance (cm) to
    the resting goal, then to the aim ``release_height`` above it where the runs have one and record it, and
    the stacks pooled over seeds, then the complete towers pooled (``spmt-rl report`` on arm runs)."""
    blocks = sorted({b for r in rows for b in r["blocks"]}, key=lambda b: int(b.removeprefix("block")))
    head = ["experiment", "seeds", *blocks, "towers complete"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, rs in _pool(rows).items():
        cells = []
        for b in blocks:
            have = [r["blocks"][b] for r in rs if b in r["blocks"]]
            if not have:
                cells.append("–")
                continue
            d = np.mean([h["final_distance"] for h in have]) * 100
            aim = [h["final_aim_distance"] for h in have if "final_aim_distance" in h]
            at_aim = (f" (aim {np.mean(aim) * 100:.2f} cm)" if len(aim) == len(have)
                      and any(a != h["final_distance"] for a, h in zip(aim, have, strict=True)) else "")
            cells.append(f"{d:.2f} cm{at_aim}, {sum(h['stacked'] for h in have)}/{sum(h['rollouts'] for h in have)}")
        towers = [r["towers"] for r in rs if "towers" in r]
        tw = f"{sum(t['complete'] for t in towers)}/{sum(t['towers'] for t in towers)}" if towers else "-"
        seeds = ", ".join(str(r["seed"]) for r in rs)
        lines.append(f"| {name} | {seeds} | " + " | ".join(cells) + f" | {tw} |")
    return "\n".join(lines)


def pooled_arm_figure(rows: Sequence[dict], key: str = "distance"):
    """Figure 6 of the paper over seeds: per block the seed-averaged mean distance to the goal against time,
    with the band from the best to the worst seed; one panel per experiment."""
    from matplotlib.figure import Figure

    groups = _pool(rows)
    fig = Figure(figsize=(6.5, 3.6 * len(groups)), dpi=100)
    axes = fig.subplots(len(groups), 1, squeeze=False)[:, 0]
    for ax, (name, rs) in zip(axes, groups.items(), strict=True):
        t = np.asarray(rs[0]["time"])
        for b in sorted(rs[0]["blocks"], key=lambda b: int(b.removeprefix("block"))):
            curves = np.array([r["blocks"][b][f"{key}_mean"] for r in rs if b in r["blocks"]]) * 100
            trained = rs[0]["blocks"][b]["trained"]
            ax.plot(t, curves.mean(0), "-" if trained else "--", marker="o", ms=3,
                    label=f"{b}{'' if trained else ' (unseen)'}")
            ax.fill_between(t, curves.min(0), curves.max(0), alpha=0.15)
        ax.set(xlabel="time [s]", ylabel="distance to the goal [cm]", ylim=(0, None),
               title=f"{name}: mean over seeds {', '.join(str(r['seed']) for r in rs)} (band: best to worst seed)")
        ax.title.set_fontsize(9)
        ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def block_of(goal) -> int:
    """The block whose goal is ``goal`` `(3,)` (inverse of :func:`~spmt_rl.experiments.presets.block_goal`)."""
    return int(round(float(np.asarray(goal).reshape(-1)[2]) / kin.BLOCK_SIZE + 0.5))


def tower_test(agent, env, towers: int, seed: int, blocks: Sequence[int] = TEST_BLOCKS) -> tuple[dict, np.ndarray]:
    """Build ``towers`` towers with ``agent``'s policy, ``blocks`` placed in order in one scene each.

    Args:
        agent: the trained agent (its goal for each block is :func:`~spmt_rl.experiments.presets.block_goal`).
        env: an ``SPMTLynxArm-v0`` env whose ``max_blocks`` allows the last block.
        towers: how many towers.
        seed: seed of the towers' first resets (each later block continues the env's random stream).
        blocks: the blocks, consecutive from 2.

    Returns:
        ``(summary, filmstrip)``: ``summary`` holds ``towers``, ``complete`` (towers whose every block stacked),
        ``heights`` (blocks stacked per tower) and ``stacked_per_block``; ``filmstrip`` is a `(240, 320 K, 3)`
        uint8 image of the first tower after each placement (its block released and settled).
    """
    import cv2

    blocks = [int(j) for j in blocks]
    if not blocks or blocks != list(range(2, 2 + len(blocks))):
        raise ValueError(f"blocks must be consecutive from 2, got {blocks}")
    rng = np.random.default_rng(seed)
    policy, H, scene = agent_policy(agent), agent.config.horizon, env.unwrapped.scene
    heights, shots = [], []
    for i in range(towers):
        placed = 0
        for n, block in enumerate(blocks):
            ep = rollout(env, policy, np.array(block_goal(block)), H, seed=None if n else int(rng.integers(2**31 - 1)),
                         reset_options={"continue_tower": True} if n else None,
                         target_offsets=getattr(agent, "target_offsets", None))  # fmt: skip
            if i == 0:
                shots.append(scene.render_overview())
            if not ep.final_info.get("stacked", False):
                break
            placed += 1
        heights.append(placed)
        log.info("tower %d/%d: %d of %d blocks stacked", i + 1, towers, placed, len(blocks))
    small = [cv2.resize(f, (320, 240), interpolation=cv2.INTER_AREA) for f in shots]
    summary = {
        "towers": towers, "complete": int(sum(h == len(blocks) for h in heights)), "heights": heights,
        "stacked_per_block": {f"block{j}": int(sum(h > n for h in heights)) for n, j in enumerate(blocks)},
        "blocks": blocks,
    }  # fmt: skip
    return summary, np.concatenate(small, axis=1).astype(np.uint8)


#: the distances an arm evaluation records per step (see the env's info keys)
_DISTANCES = ("distance", "true_distance", "aim_distance")


def evaluate_arm(run_dir: Path, agent, env, preset: str | None, rollouts: int, seed: int,
                 blocks: Sequence[int] | None = None, towers: int | None = None) -> dict:
    """Test an arm run's policy (see the module docstring); write and return ``results.json``'s contents.

    Args:
        run_dir: the run directory.
        agent: the trained agent.
        env: an ``SPMTLynxArm-v0`` env (made with the run's ``env_kwargs``).
        preset: the preset's name, for ``results.json``.
        rollouts: rollouts per block.
        seed: seed of the rollouts' reset seeds.
        blocks: the blocks to test; default 2..6, or for a single-target run (the per-block baseline)
            its own block only.
        towers: towers of the tower test (:func:`tower_test`, with seed ``seed + 1``); default ``rollouts``
            for a run trained on several blocks, 0 (no tower test) for a single-target run.
    """
    run_dir = Path(run_dir)
    trained = {tuple(np.round(t, 6)) for t in agent.training_targets}
    if blocks is None:
        blocks = TEST_BLOCKS if len(trained) > 1 else (block_of(agent.training_targets[0]),)
    rng = np.random.default_rng(seed)
    H = agent.config.horizon
    policy = agent_policy(agent)
    per_block = {}
    for block in blocks:
        goal = np.array(block_goal(block))
        eps = [rollout(env, policy, goal, H, seed=int(rng.integers(2**31 - 1)), info_keys=_DISTANCES,
                       target_offsets=getattr(agent, "target_offsets", None))
               for _ in range(rollouts)]  # fmt: skip
        per_block[f"block{block}"] = r = {"goal": goal.tolist(), "trained": tuple(np.round(goal, 6)) in trained}
        for key in _DISTANCES:
            d = np.concatenate([e.info[key] for e in eps])  # (R, H + 1)
            r.update({f"{key}_mean": d.mean(0).tolist(), f"{key}_se95": se95(d).tolist(),
                      f"final_{key}": float(d[:, -1].mean())})
        r.update({
            "stacked": int(sum(bool(e.final_info.get("stacked", False)) for e in eps)),
            "tower_intact": int(sum(bool(e.final_info.get("tower_intact", True)) for e in eps)),
            "rollouts": len(eps),
        })
        log.info("block %d: final distance %.4f m (true %.4f m), stacked %d/%d", block, r["final_distance"],
                 r["final_true_distance"], r["stacked"], r["rollouts"])
    t = agent.spec.dt * np.arange(len(next(iter(per_block.values()))["distance_mean"]))
    results = run_summary(run_dir, [agent], preset)
    results.update({"protocol": PROTOCOL_NAME, "rollouts_per_block": rollouts, "eval_seed": seed, "time": t.tolist(),
                    "blocks": per_block})
    artifacts = [
        (key, f"eval/{key}", distance_figure(t, per_block, key,
                                             f"SPMT-PILCO block stacking ({label}, {rollouts} rollouts)"))
        for key, label in (("distance", "tracked"), ("true_distance", "ground truth"))
    ]  # fmt: skip
    if towers is None:
        towers = rollouts if len(trained) > 1 else 0
    if towers:
        results["towers"], strip = tower_test(agent, env, towers, seed + 1)
        artifacts.append(("tower_filmstrip", "eval/tower_filmstrip", strip))
        log.info("tower test: %d of %d towers complete", results["towers"]["complete"], towers)
    write_results(run_dir, results, artifacts, step=len(agent.rollouts))
    return results


def report_arm(rows: Sequence[dict], figure: Path | None = None) -> str:
    """:func:`arm_report` of arm runs' ``results.json``; with ``figure`` (a path), the paper's Figure 6 over
    seeds (:func:`pooled_arm_figure`) saved there."""
    if figure is not None:
        save_figure(pooled_arm_figure(rows), figure)
    return arm_report(rows)


#: Test rollouts per block, and the protocol's name in ``results.json``.
EVAL_ROLLOUTS, PROTOCOL_NAME = 10, "arm"


def _evaluate(run_dir: Path, agents: Sequence, env, preset: dict, rollouts: int, seed: int) -> dict:
    return evaluate_arm(run_dir, agents[0], env, preset.get("name"), rollouts, seed)


#: the block-stacking protocol
PROTOCOL = Protocol(PROTOCOL_NAME, _evaluate, rollouts=EVAL_ROLLOUTS, report=report_arm)
register_protocol("SPMTLynxArm-v0", PROTOCOL)
