"""spmt-rl: data-efficient, target-conditioned reinforcement learning (multiple-target PILCO).

Importing the package registers its Gymnasium environments (``SPMTCartPole-v0``, ``SPMTLynxArm-v0``)
by name only; the environments' modules load when an environment is made.

Layers: :mod:`spmt_rl` itself holds the maths and data (``moments``, ``gp``, ``spec``, ``data``,
``optim``, ``rollout``); :mod:`spmt_rl.envs` and :mod:`spmt_rl.agents` build on it and not on each
other; :mod:`spmt_rl.experiments` (presets, protocols, reports, the ``spmt-rl`` command) sits on top.
"""

from spmt_rl.checker import GoalEnvError, check_goal_env
from spmt_rl.envs.registration import register_envs as _register_envs
from spmt_rl.spec import GoalEnvSpec

__version__ = "0.1.0"
__all__ = ["GoalEnvError", "GoalEnvSpec", "__version__", "check_goal_env"]

_register_envs()
