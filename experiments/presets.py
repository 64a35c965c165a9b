"""Named experiment configurations: an env, an agent configuration and a trial budget.

Every preset is a :class:`Preset`; its agent settings are a full
:class:`~spmt_rl.agents.AgentConfig`, whose defaults are the agent's own (a field not set here has
the agent's default; ``horizon=None`` is the env's time limit). Paper section 5.1 (cart-pole) and
5.2 (block stacking) unless stated.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from spmt_rl.agents import AgentConfig
from spmt_rl.envs.lynx_kinematics import BLOCK_SIZE

__all__ = ["PRESETS", "TEST_BLOCKS", "TOWER_XY", "TRAIN_BLOCKS", "Preset", "block_goal", "make_env"]

TRAIN_BLOCKS = (2, 4, 5)  #: the blocks the arm trains on (paper section 5.2)
TEST_BLOCKS = (2, 3, 4, 5, 6)  #: the blocks it is tested on (3 interpolates, 6 extrapolates)
TOWER_XY = (0.15, -0.06)  #: the tower's position on the table (m), as in ``SPMTLynxArm-v0``


@dataclass(frozen=True)
class Preset:
    """A named experiment.

    Attributes:
        env_id: the Gymnasium id.
        agent: the agent's configuration (its ``seed`` is replaced by the run's seed).
        trials: the trial budget (random rollouts included); per controller when ``independent``.
        independent: train one single-target agent per training target (the paper's Experiment 3) and
            test with the controller of the nearest training target. Controller ``i`` of a run with
            seed ``s`` uses seed ``s * n + i`` (``n`` training targets), so runs never share seeds.
        env_kwargs: keyword arguments of ``gym.make`` (training and evaluation).
        description: one line for ``spmt-rl train --help``.
        covered: the cart-pole's judged range: the "covered" results average over the test targets with
            ``|tau| <= covered`` m (the paper's claim is about 1.2 m).
    """

    env_id: str
    agent: AgentConfig
    trials: int
    independent: bool = False
    env_kwargs: dict = field(default_factory=dict)
    description: str = ""
    covered: float = 1.2


def block_goal(block: int, tower_xy=TOWER_XY, b: float = BLOCK_SIZE) -> tuple[float, float, float]:
    """The goal of block ``block`` (>= 2): ``b`` above a tower of ``block - 1`` blocks, ``(x, y, z)`` in m."""
    if block < 2:
        raise ValueError(f"block must be >= 2 (block 1 is the tower's base), got {block}")
    return (float(tower_xy[0]), float(tower_xy[1]), (block - 0.5) * b)


def _xi(*diag: float) -> list[list[float]]:
    return np.diag(diag).tolist()


_FIVE = [[-1.0], [-0.5], [0.0], [0.5], [1.0]]
# 150 L-BFGS iterations per policy search, as PILCO's cart-pole; one restart per search (see docs/history.md)
_CARTPOLE_SEARCH = dict(policy_iters=150, policy_restarts=1)
# With five targets: restarts only in the first four policy trials (in the tracked five-target runs no
# later restart ever won; the skipped perturbations are still drawn, so a run whose later restarts would
# have lost is unchanged bit for bit; single-target controllers keep them, theirs won as late as trial 8),
# and a search ends once it improved its objective by less than 1e-4 (relative) over 10 iterations (past
# the first trials the warm-started search gains 0.05-0.2 % in all its 150 iterations). See docs/history.md.
# And a beam of three policies through the first eight policy trials, the best acting: which swing-up a
# five-target run settles in is decided in its first trials, and a single search settled in a split or slow
# optimum on 3 of 5 seeds of Exp. 1, the beam on 1 of 10, at the edge of the range. Each of those trials
# runs three searches: 38-85 min of training per seed against 16-39 without, two runs sharing two cores
# (docs/results/cartpole.md, docs/history.md).
_FIVE_TARGET_SEARCH = dict(_CARTPOLE_SEARCH, restart_trials=4, policy_stall_rtol=1e-4, beam_size=3, beam_trials=8)
# The search's propagation steps through torch.compile: 0.45-0.85x the time per evaluation, after a
# compilation per process of 50-95 s (15-35 s from inductor's cache) (docs/results/benchmarks.md).
_COMPILED = dict(compile=True)
# Each policy search shared by two processes of one thread (two cores), the training targets split
# between them (a single-target controller, Exp. 3, has nothing to split and runs in one process).
_TWO_CORES = dict(search_workers=2, threads=1, **_COMPILED)
# The arm: one torch thread (its GP and policy are small; more threads only slow runs that share the cores).
_ARM = dict(policy="affine", policy_iters=150, threads=1)
# Five random rollouts first (the per-block controllers, arm-stack-release): with absolute commands a policy
# rollout reaches its configuration in one step, so it adds one or two informative transitions and its other
# steps repeat them, while a random rollout adds ten. With one random rollout the per-block model is too poor
# to place block 4 reliably (docs/history.md).
_ARM_RANDOM5 = dict(_ARM, random_rollouts=5)
# Where arm-stack-release holds the block before the release: 8 mm above its resting goal. Aimed at the
# resting goal itself, every downward calibration error presses the block into the tower; a scripted placer
# stacked 3-7 of 10 there and 8-10 of 10 from 8 mm above (docs/history.md).
_RELEASE_HEIGHT = 0.008


def _arm_stack(commands: int = 0, **agent) -> AgentConfig:
    """The paper's block-stacking agent: the goals of blocks 2, 4 and 5, Xi = b^2/4 I on the block position
    (and 0 on ``commands`` command dims of the state), and ``agent``."""
    xi = _xi(*(BLOCK_SIZE**2 / 4,) * 3, *(0.0,) * commands)
    return AgentConfig([list(block_goal(j)) for j in TRAIN_BLOCKS], xi, **agent)


# arm-tower: the state holds the last servo command as well as the block (the arm env's observe_command), so
# the model sees where this episode's calibration puts the arm and an affine policy on [x, u_prev, tau - x]
# can correct its own miss from one step to the next; the learner's cost asks for a level gripper
# (level_weight = b: a block released from a tilted gripper falls off a tall tower); the first two steps aim
# 3 cm above the place target, so that the first, coarsest move cannot press the block into the tower; the
# block is released 8 mm above its resting goal (docs/history.md, block stacking).
_TOWER_ENV = {"release_height": _RELEASE_HEIGHT, "observe_command": True, "level_weight": BLOCK_SIZE}
_APPROACH = dict(approach_offset=[0.0, 0.0, 0.03], approach_steps=2)
# arm-tower-feedback: arm-tower with the feedback policy moving the last command by up to u_max a step,
# u = c + u_max sin(K r), r the cost's residual (the block's offset from its aim and the gripper's tilt):
# an integral controller that rests exactly where the cost is zero, at every target, so it reaches the
# unseen block 6 as well as the training blocks, and corrects the servos' calibration errors from the
# camera's view. A step bound of u_max / 2 was slower and stacked less. It climbs from the start over
# several steps, so it aims above the tower for three steps, not two: with two, a block still below the
# tower top at the tower's side struck it in 3 of 10 episodes at block 6 on one seed of five
# (docs/history.md, block stacking).
_FEEDBACK = dict(_ARM_RANDOM5, policy="feedback", policy_increment=1.0, **dict(_APPROACH, approach_steps=3))


PRESETS: dict[str, Preset] = {
    "cartpole-single": Preset(
        "SPMTCartPole-v0", AgentConfig([[0.0]], _xi(0, 0, 0, 0), **_CARTPOLE_SEARCH, **_COMPILED), trials=15,
        description="one target (tau = 0), 15 trials",
    ),
    "cartpole-exp1": Preset(
        "SPMTCartPole-v0", AgentConfig(_FIVE, _xi(0.1**2, 0, 0, 0), **_FIVE_TARGET_SEARCH, **_TWO_CORES), trials=20,
        description="Experiment 1: five targets, Xi = diag(0.1^2, 0, 0, 0), 20 trials",
    ),
    "cartpole-auto": Preset(
        "SPMTCartPole-v0",
        AgentConfig(_FIVE, _xi(0.1**2, 0, 0, 0), target_proposal="worst_predicted", max_training_targets=8,
                    **_FIVE_TARGET_SEARCH, **_TWO_CORES),
        trials=20, covered=1.5,
        description="Experiment 1 with active target proposal: up to 3 more training targets over [-1.5, 1.5] m",
    ),
    "cartpole-exp2": Preset(
        "SPMTCartPole-v0", AgentConfig(_FIVE, _xi(0, 0, 0, 0), **_FIVE_TARGET_SEARCH, **_TWO_CORES), trials=20,
        description="Experiment 2: five targets, Xi = 0, 20 trials",
    ),
    "cartpole-exp3": Preset(
        "SPMTCartPole-v0", AgentConfig(_FIVE, _xi(0, 0, 0, 0), **_CARTPOLE_SEARCH, **_TWO_CORES), trials=10,
        independent=True,
        description="Experiment 3: five independent single-target controllers, 10 trials each",
    ),
    "arm-stack": Preset(
        "SPMTLynxArm-v0", _arm_stack(**_ARM),
        trials=16, description="block stacking: blocks 2, 4, 5, Xi = b^2/4 I, affine policy, 16 trials",
    ),
    "arm-stack-release": Preset(
        "SPMTLynxArm-v0", _arm_stack(**_ARM_RANDOM5), trials=16, env_kwargs={"release_height": _RELEASE_HEIGHT},
        description="arm-stack aiming 8 mm above each resting goal, from five random rollouts",
    ),
    "arm-tower": Preset(
        "SPMTLynxArm-v0", _arm_stack(commands=4, **_ARM_RANDOM5, **_APPROACH), trials=16, env_kwargs=_TOWER_ENV,
        description="tower building: arm-stack-release with the last servo command in the state, a level "
                    "gripper and an approach from 3 cm above",
    ),
    "arm-tower-feedback": Preset(
        "SPMTLynxArm-v0", _arm_stack(commands=4, **_FEEDBACK), trials=16, env_kwargs=_TOWER_ENV,
        description="tower building: arm-tower with the feedback policy, an integral controller on the cost's "
                    "residual that rests exactly at every target, aimed above the tower for 3 steps",
    ),
    "arm-stack-narrow": Preset(
        "SPMTLynxArm-v0", _arm_stack(**_ARM), trials=16, env_kwargs={"cost_width": BLOCK_SIZE},
        description="arm-stack with a cost width of b instead of 2 b",
    ),
    **{
        f"arm-block{j}": Preset(
            "SPMTLynxArm-v0", AgentConfig([list(block_goal(j))], _xi(0, 0, 0), **_ARM_RANDOM5), trials=10,
            description=f"per-block baseline: one affine controller for block {j}, 10 trials (5 random)",
        )
        for j in TEST_BLOCKS
    },
    **{
        f"arm-tower-block{j}": Preset(
            "SPMTLynxArm-v0", AgentConfig([list(block_goal(j))], _xi(*(0.0,) * 7), **_ARM_RANDOM5, **_APPROACH),
            trials=10, env_kwargs=_TOWER_ENV,
            description=f"per-block baseline of arm-tower: one affine controller for block {j}, its settings, "
                        "10 trials (5 random)",
        )
        for j in TEST_BLOCKS
    },
    **{
        f"arm-tower-feedback-block{j}": Preset(
            "SPMTLynxArm-v0", AgentConfig([list(block_goal(j))], _xi(*(0.0,) * 7), **_FEEDBACK),
            trials=10, env_kwargs=_TOWER_ENV,
            description=f"per-block baseline of arm-tower-feedback: one feedback controller for block {j}, its "
                        "settings, 10 trials (5 random)",
        )
        for j in TEST_BLOCKS
    },
    "cartpole-tiny": Preset(
        "SPMTCartPole-v0",
        AgentConfig([[-0.5], [0.5]], _xi(0, 0, 0, 0), horizon=10, num_basis=10, policy_iters=5, gp_iters=30),
        trials=3, description="a seconds-long smoke test",
    ),
    "cartpole-tiny-independent": Preset(
        "SPMTCartPole-v0",
        AgentConfig([[-0.5], [0.5]], _xi(0, 0, 0, 0), horizon=10, num_basis=10, policy_iters=5, gp_iters=30),
        trials=2, independent=True, description="a seconds-long smoke test of independent controllers",
    ),
}


def make_env(env_id: str, **kwargs):
    """``gym.make(env_id, **kwargs)`` with the spmt-rl environments registered."""
    import gymnasium as gym

    from spmt_rl.envs.registration import register_envs

    register_envs()
    return gym.make(env_id, **kwargs)
