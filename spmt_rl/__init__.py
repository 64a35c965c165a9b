"""spmt-rl: data-efficient, target-conditioned reinforcement learning (multiple-target PILCO).

Importing the package registers its Gymnasium environments (``SPMTCartPole-v0``, ``SPMTLynxArm-v0``).
"""

from spmt_rl import envs as _envs  # noqa: F401  (registers the environments)
from spmt_rl.spec import GoalEnvSpec

__version__ = "0.1.0"
__all__ = ["GoalEnvSpec", "__version__"]
