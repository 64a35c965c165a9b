"""The block-stacking experiment of paper section 5.2 (Figure 6) on ``SPMTLynxArm-v0``.

Block ``j`` (2..6) is stacked on a tower of ``j - 1`` blocks; its goal is ``b`` above the tower's top,
``(tower_x, tower_y, (j - 1/2) b)``. Training uses blocks 2, 4 and 5 only; the test rolls the
learned policy out 10 times for every block 2..6 (3 is interpolation, 6 extrapolation) and reports

* the distance of the block to its goal after every control step (mean and 95 % standard error),
  both as the camera-based tracker sees it and from the simulator's ground truth;
* the final distance (at 5 s, just before the release);
* the successful stacks: after the release the block rests on the intact tower, within ``b / 2`` of
  its axis and ``b / 4`` of the goal height (``info["stacked"]`` of the environment).

:func:`evaluate_arm` writes ``results.json``, ``figures/distance.png`` (the Figure 6 analog) and the
same figure to TensorBoard (``eval/distance``).

:func:`affine_extrapolation` measures what any policy of the paper's class can reach at the test
blocks: with ideal servos the held block comes to rest at ``FK(u)``, and at a fixed point ``x = tau``
the affine policy commands ``u = sin(A1 tau + b)``, a sine of an affine function of the goal height. It
fits that family exactly to the training blocks (many starts; every exact fit is one policy that an
ideal learner could end with) and reports the resulting errors at every block.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

__all__ = [
    "TEST_BLOCKS", "TRAIN_BLOCKS", "affine_extrapolation", "block_goal", "block_of", "distance_figure", "evaluate_arm",
]

log = logging.getLogger(__name__)

TRAIN_BLOCKS = (2, 4, 5)
TEST_BLOCKS = (2, 3, 4, 5, 6)
TOWER_XY = (0.15, -0.06)  #: the tower's position on the table (m), as in ``SPMTLynxArm-v0``


def block_goal(block: int, tower_xy=TOWER_XY, b: float | None = None) -> tuple[float, float, float]:
    """The goal of block ``block`` (>= 2): ``b`` above a tower of ``block - 1`` blocks."""
    from spmt_rl.envs.lynx_kinematics import BLOCK_SIZE

    b = BLOCK_SIZE if b is None else b
    if block < 2:
        raise ValueError(f"block must be >= 2 (block 1 is the tower's base), got {block}")
    return (float(tower_xy[0]), float(tower_xy[1]), (block - 0.5) * b)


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

    from spmt_rl.envs import lynx_kinematics as kin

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


def _se95(x: np.ndarray) -> list[float]:
    """95 % standard error of the mean over the rows of ``x`` (zeros for one row)."""
    n = x.shape[0]
    return (1.96 * x.std(0, ddof=1) / np.sqrt(n)).tolist() if n > 1 else [0.0] * x.shape[1]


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


def block_of(goal) -> int:
    """The block whose goal is ``goal`` `(3,)` (inverse of :func:`block_goal`)."""
    from spmt_rl.envs.lynx_kinematics import BLOCK_SIZE

    return int(round(float(np.asarray(goal).reshape(-1)[2]) / BLOCK_SIZE + 0.5))


def evaluate_arm(run_dir: Path, rollouts: int = 10, seed: int = 12345, agent=None, env=None,
                 blocks: tuple[int, ...] | None = None) -> dict:
    """Test the run's policy (see the module docstring); returns the results dict.

    Args:
        blocks: the blocks to test; default 2..6, or for a single-target run (the per-block baseline)
            its own block only.
    """
    import gymnasium as gym

    import spmt_rl  # noqa: F401  (registers the environments)
    from spmt_rl.agents.spmt_pilco import SPMTPILCO

    run_dir = Path(run_dir)
    env = env or gym.make("SPMTLynxArm-v0")
    if agent is None:
        ckpt = run_dir / "checkpoint.pt"
        if not ckpt.exists():
            raise FileNotFoundError(f"no checkpoint.pt in {run_dir}")
        agent = SPMTPILCO.load(ckpt, env, progress=False)
    trained = {tuple(np.round(t, 6)) for t in agent.training_targets}
    if blocks is None:
        blocks = TEST_BLOCKS if len(trained) > 1 else (block_of(agent.training_targets[0]),)
    rng = np.random.default_rng(seed)
    H = agent.config.horizon
    per_block = {}
    for block in blocks:
        goal = np.array(block_goal(block))
        dist, true_dist, stacked, intact = [], [], [], []
        for _ in range(rollouts):
            obs, info = env.reset(seed=int(rng.integers(2**31 - 1)), options={"target": goal})
            d, td = [info["distance"]], [info["true_distance"]]
            for _ in range(H):
                action, _ = agent.predict(obs)
                obs, _, term, trunc, info = env.step(action)
                d.append(info["distance"])
                td.append(info["true_distance"])
                if term or trunc:
                    break
            dist.append(d)
            true_dist.append(td)
            stacked.append(bool(info.get("stacked", False)))
            intact.append(bool(info.get("tower_intact", True)))
        dist, true_dist = np.array(dist), np.array(true_dist)
        n = len(dist)
        per_block[f"block{block}"] = {
            "goal": goal.tolist(),
            "trained": tuple(np.round(goal, 6)) in trained,
            "distance_mean": dist.mean(0).tolist(),
            "distance_se95": _se95(dist),
            "true_distance_mean": true_dist.mean(0).tolist(),
            "true_distance_se95": _se95(true_dist),
            "final_distance": float(dist[:, -1].mean()),
            "final_true_distance": float(true_dist[:, -1].mean()),
            "stacked": int(sum(stacked)),
            "tower_intact": int(sum(intact)),
            "rollouts": n,
        }
        r = per_block[f"block{block}"]
        log.info("block %d: final distance %.4f m (true %.4f m), stacked %d/%d", block, r["final_distance"],
                 r["final_true_distance"], r["stacked"], n)
    t = agent.spec.dt * np.arange(len(next(iter(per_block.values()))["distance_mean"]))
    hist = agent.history
    results = {
        "run_dir": str(run_dir),
        "trials": len(agent.rollouts),
        "experience_s": float(sum(len(r["states"]) for r in agent.rollouts) * agent.spec.dt),
        "training_targets": agent.training_targets.tolist(),
        "config": {k: v for k, v in vars(agent.config).items() if k != "extra"},
        "rollouts_per_block": rollouts,
        "eval_seed": seed,
        "time": t.tolist(),
        "blocks": per_block,
        "wall_time_s": {
            "model_fit": float(sum(h.get("model_fit_s", 0.0) for h in hist)),
            "policy_search": float(sum(h.get("policy_search_s", 0.0) for h in hist)),
            "rollout": float(sum(h.get("rollout_s", 0.0) for h in hist)),
        },
    }
    (run_dir / "figures").mkdir(parents=True, exist_ok=True)
    for key, label in (("distance", "tracked"), ("true_distance", "ground truth")):
        fig = distance_figure(t, per_block, key, f"SPMT-PILCO block stacking ({label}, {rollouts} rollouts)")
        fig.savefig(run_dir / "figures" / f"{key}.png")
        try:
            from torch.utils.tensorboard import SummaryWriter

            with SummaryWriter(str(run_dir)) as w:
                w.add_figure(f"eval/{key}", fig, len(agent.rollouts))
        except ImportError:  # pragma: no cover - tensorboard is a dependency
            pass
    (run_dir / "results.json").write_text(json.dumps(results, indent=2))
    return results
