"""Learners (installed as ``spmt_rl.agents``): the SPMT-PILCO agent and its parts, each in its own module.

* :mod:`~spmt_rl.agents.spmt_pilco`: the learner (:class:`SPMTPILCO`): the trial loop, acting, save and load.
* :mod:`~spmt_rl.agents.config`: its configuration (:class:`AgentConfig`) and the one validation of it.
* :mod:`~spmt_rl.agents.policies`: target-conditioned policies (RBF, affine, feedback), their input features
  and the registry that names them (:data:`POLICY_ALIASES`, :func:`register_policy`).
* :mod:`~spmt_rl.agents.propagation`: the analytic multi-target trajectory prediction.
* :mod:`~spmt_rl.agents.search`: the policy search: one search, restarts, the beam.
* :mod:`~spmt_rl.agents.targets`: target selection (Eq. 25), the curriculum and active target proposal.
* :mod:`~spmt_rl.agents.callbacks`: progress, TensorBoard and checkpoint callbacks of ``learn``.
* :mod:`~spmt_rl.agents.checkpoint`: saving and restoring an agent.
* :mod:`~spmt_rl.agents.workers`: processes that share one policy search's objective.
"""

from spmt_rl.agents.callbacks import CheckpointCallback, ProgressCallback, TensorBoardCallback
from spmt_rl.agents.config import AgentConfig, check_config
from spmt_rl.agents.policies import (
    POLICY_ALIASES,
    AffinePolicy,
    FeedbackPolicy,
    Policy,
    PolicyFeatures,
    RBFPolicy,
    make_policy,
    register_policy,
)
from spmt_rl.agents.propagation import Propagator, Trajectory
from spmt_rl.agents.spmt_pilco import SPMTPILCO

__all__ = [
    "POLICY_ALIASES",
    "SPMTPILCO",
    "AffinePolicy",
    "AgentConfig",
    "CheckpointCallback",
    "FeedbackPolicy",
    "Policy",
    "PolicyFeatures",
    "ProgressCallback",
    "Propagator",
    "RBFPolicy",
    "TensorBoardCallback",
    "Trajectory",
    "check_config",
    "make_policy",
    "register_policy",
]
