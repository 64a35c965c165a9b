"""Learners (installed as ``spmt_rl.agents``): the SPMT-PILCO agent, its policies and propagation.

* :mod:`~spmt_rl.agents.spmt_pilco`: the algorithm (:class:`SPMTPILCO`, :class:`AgentConfig`).
* :mod:`~spmt_rl.agents.policies`: target-conditioned policies (RBF, affine, feedback) and their input features.
* :mod:`~spmt_rl.agents.propagation`: the analytic multi-target trajectory prediction.
* :mod:`~spmt_rl.agents.callbacks`: progress, TensorBoard and checkpoint callbacks of ``learn``.
* :mod:`~spmt_rl.agents.checkpoint`: saving and restoring an agent.
"""

from spmt_rl.agents.callbacks import CheckpointCallback, ProgressCallback, TensorBoardCallback
from spmt_rl.agents.policies import AffinePolicy, FeedbackPolicy, PolicyFeatures, RBFPolicy, make_policy
from spmt_rl.agents.propagation import Propagator, Trajectory
from spmt_rl.agents.spmt_pilco import SPMTPILCO, AgentConfig

__all__ = [
    "SPMTPILCO",
    "AffinePolicy",
    "FeedbackPolicy",
    "AgentConfig",
    "CheckpointCallback",
    "PolicyFeatures",
    "ProgressCallback",
    "Propagator",
    "RBFPolicy",
    "TensorBoardCallback",
    "Trajectory",
    "make_policy",
]
