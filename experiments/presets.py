"""Named experiment configurations: an env, an agent configuration and a trial budget.

Every preset is a :class:`Preset`; its agent settings are a full
:class:`~spmt_rl.agents.AgentConfig`, whose defaults are the agent's own (a field not set here has
the agent's default; ``horizon=None`` is the env's time limit). Paper section 5.1 (cart-pole) and
5.2 (block stacking) unless stated.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from spmt_rl.agents import AgentConfig
from spmt_rl.envs.lynx_kinematics import BLOCK_SIZE
from spmt_rl.envs.robotics import reacher_ik

__all__ = ["PRESETS", "TASK_SEARCH", "TEST_BLOCKS", "TOWER_XY", "TRAIN_BLOCKS", "Preset", "block_goal", "env_preset",
           "make_env"]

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
        evaluation: the experiment's own defaults for ``spmt-rl evaluate``: ``rollouts`` and the protocol's
            options (the goal-conditioned protocol's ``test_targets``, say); given ones win.
    """

    env_id: str
    agent: AgentConfig
    trials: int
    independent: bool = False
    env_kwargs: dict = field(default_factory=dict)
    description: str = ""
    covered: float = 1.2
    evaluation: dict = field(default_factory=dict)


def block_goal(block: int, tower_xy=TOWER_XY, b: float = BLOCK_SIZE) -> tuple[float, float, float]:
    """The goal of block ``block`` (>= 2): ``b`` above a tower of ``block - 1`` blocks, ``(x, y, z)`` in m."""
    if block < 2:
        raise ValueError(f"block must be >= 2 (block 1 is the tower's base), got {block}")
    return (float(tower_xy[0]), float(tower_xy[1]), (block - 0.5) * b)


def _xi(*diag: float) -> list[list[float]]:
    return np.diag(diag).tolist()


_FIVE = [[-1.0], [-0.5], [0.0], [0.5], [1.0]]
#: fingertip targets in Reacher-v5's disc of radius 0.2 m (m), spread over its four quadrants (for
#: ``reacher-joint``, the joint angles that reach them, Xi = (0.2 rad)^2 I on them)
_REACHER_TARGETS = [[0.1, 0.1], [-0.1, 0.1], [0.0, -0.15], [0.15, -0.05], [-0.12, -0.08]]
#: FetchReach-v4's gripper start (m), the centre of the goals it draws (initial_gripper_xpos, rounded)
FETCH_HOME = (1.3418, 0.7491, 0.5347)


def _tetrahedron(centre, half: float) -> list[list[float]]:
    """The four corners of a regular tetrahedron in the cube ``centre +- half``: targets that span 3-D space."""
    corners = ((1, 1, 1), (1, -1, -1), (-1, 1, -1), (-1, -1, 1))
    return [[round(c + half * v, 6) for c, v in zip(centre, corner, strict=True)] for corner in corners]
# PILCO's cart-pole search: 150 L-BFGS iterations and one restart (docs/history.md#policy-search-settings)
_CARTPOLE_SEARCH = dict(policy_iters=150, policy_restarts=1)
# five targets: restarts in the first four policy trials, stalled searches end, and a beam of three policies
# through the first eight, against the split and slow optima
# (docs/history.md#the-slow-swing-up-of-experiment-1-seed-4)
#: the search of a task given by ``spmt-rl train --env`` (any policy): the five-target search without the beam
TASK_SEARCH = dict(_CARTPOLE_SEARCH, restart_trials=4, policy_stall_rtol=1e-4)
_FIVE_TARGET_SEARCH = dict(TASK_SEARCH, beam_size=3, beam_trials=8)
# the search's propagation compiled with torch.compile (docs/results/benchmarks.md)
_COMPILED = dict(compile=True)
# each search shared by two one-thread processes, the targets split between them
# (docs/guide/agent.md#using-several-cores)
_TWO_CORES = dict(search_workers=2, threads=1, **_COMPILED)
# the arm: the paper's affine policy, one torch thread (docs/history.md#block-stacking)
_ARM = dict(policy="affine", policy_iters=150, threads=1)
# five random rollouts first: a policy rollout of the arm adds one or two informative transitions, a random one
# ten (docs/history.md#block-stacking)
_ARM_RANDOM5 = dict(_ARM, random_rollouts=5)
# the block is released 8 mm above its resting goal, so that calibration errors do not press it into the tower
# (docs/history.md#block-stacking)
_RELEASE_HEIGHT = 0.008


def _arm_stack(commands: int = 0, **agent) -> AgentConfig:
    """The paper's block-stacking agent: the goals of blocks 2, 4 and 5, Xi = b^2/4 I on the block position
    (and 0 on ``commands`` command dims of the state), and ``agent``."""
    xi = _xi(*(BLOCK_SIZE**2 / 4,) * 3, *(0.0,) * commands)
    return AgentConfig([list(block_goal(j)) for j in TRAIN_BLOCKS], xi, **agent)


# arm-tower: the last servo command in the state, a level gripper in the learner's cost, the first two steps
# aimed 3 cm above the place target (docs/history.md#block-stacking)
_TOWER_ENV = {"release_height": _RELEASE_HEIGHT, "observe_command": True, "level_weight": BLOCK_SIZE}
_APPROACH = dict(approach_offset=[0.0, 0.0, 0.03], approach_steps=2)
# arm-tower-feedback: the feedback policy moving the last command, an integral controller on the cost's residual
# that rests at every target, aimed above the tower for three steps (docs/history.md#block-stacking)
_FEEDBACK = dict(_ARM_RANDOM5, policy="feedback", policy_increment=1.0, **dict(_APPROACH, approach_steps=3))


# FetchReach: the feedback policy, four targets spanning the goal cube; tested, as its community tests it, on
# one episode at each of 100 goals the env draws itself
_FETCH_REACH = AgentConfig(_tetrahedron(FETCH_HOME, 0.1), _xi(0.05**2, 0.05**2, 0.05**2), policy="feedback",
                           policy_iters=100, threads=1)
_DRAWN_GOALS = {"rollouts": 1, "test_targets": 100}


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
    # a task of one's own, added as a user would: the env is examples/goal_pendulum.py (docs/guide/new-task.md)
    "pendulum-swingup": Preset(
        "examples.goal_pendulum:GoalPendulum-v0",
        AgentConfig([[np.pi - 0.3], [np.pi], [np.pi + 0.3]], _xi(0, 0), num_basis=50, **TASK_SEARCH, threads=1),
        trials=10, description="a task of one's own: a pendulum held at a target angle in [pi - 0.4, pi + 0.4]",
    ),
    # the community's tasks through the adapter (spmt_rl.envs.robotics; the `robotics` extra)
    "fetch-reach": Preset(
        "SPMTFetchReach-v4", _FETCH_REACH, trials=3, evaluation=_DRAWN_GOALS,
        description="FetchReach-v4: a proportional controller on the gripper's error, 4 targets, 3 episodes",
    ),
    "fetch-reach-affine": Preset(
        "SPMTFetchReach-v4", replace(_FETCH_REACH, policy="affine"), trials=10, evaluation=_DRAWN_GOALS,
        description="fetch-reach with the paper's affine policy instead, 10 episodes (the ablation)",
    ),
    "reacher-joint": Preset(
        "SPMTReacherJoint-v5",
        AgentConfig(reacher_ik(_REACHER_TARGETS).round(6).tolist(), _xi(0.2**2, 0.2**2, 0, 0), policy="feedback",
                    policy_iters=100, threads=1),
        trials=3, evaluation=_DRAWN_GOALS,
        description="Reacher-v5, the target in joint angles (inverse kinematics given): a PD controller, 3 episodes",
    ),
    "reacher": Preset(
        "SPMTReacher-v5",
        AgentConfig(_REACHER_TARGETS, _xi(0, 0, 0, 0, 0.03**2, 0.03**2), num_basis=50, **TASK_SEARCH, threads=1),
        trials=30, evaluation=_DRAWN_GOALS, env_kwargs={"action_repeat": 5, "max_episode_steps": 10},
        description="Reacher-v5, the fingertip's goal in metres: RBF policy at 10 Hz, 30 episodes",
    ),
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


def env_preset(env_id: str, targets, policy: str = "rbf", trials: int = 10) -> Preset:
    """The experiment of ``spmt-rl train --env``: any registered env that ships a ``GoalEnvSpec``, the given
    training targets `(n, T)`, ``policy`` with :data:`TASK_SEARCH`, and ``trials`` trials."""
    return Preset(env_id, AgentConfig([list(np.atleast_1d(t)) for t in targets], policy=policy, **TASK_SEARCH),
                  trials=trials, description=f"{env_id}: {len(targets)} training targets, {policy} policy")


def make_env(env_id: str, **kwargs):
    """``gym.make(env_id, **kwargs)`` with the spmt-rl environments registered.

    An id ``module:EnvId`` (Gymnasium's form for an env that a module registers when imported) imports
    ``module`` first, from the installed packages or, failing that, from the current directory, as
    ``python -m`` would: ``examples.goal_pendulum:GoalPendulum-v0`` from the repository's root.
    """
    import gymnasium as gym

    from spmt_rl.envs.registration import register_envs

    register_envs()
    if ":" in env_id:
        _import_from_here(env_id.split(":", 1)[0])
    return gym.make(env_id, **kwargs)


def _import_from_here(module: str) -> None:
    import importlib
    import os
    import sys

    try:
        importlib.import_module(module)
    except ModuleNotFoundError as e:
        here = os.getcwd()
        if here in sys.path or not (e.name == module or module.startswith(f"{e.name}.")):
            raise
        sys.path.insert(0, here)
        importlib.import_module(module)
