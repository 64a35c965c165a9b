"""Learners (installed as ``spmt_rl.agents``): the SPMT-PILCO agent, its policies and propagation."""

from spmt_rl.agents.policies import AffinePolicy, PolicyFeatures, RBFPolicy, make_policy
from spmt_rl.agents.propagation import Propagator, Trajectory
from spmt_rl.agents.spmt_pilco import SPMTPILCO, AgentConfig

__all__ = [
    "SPMTPILCO",
    "AffinePolicy",
    "AgentConfig",
    "PolicyFeatures",
    "Propagator",
    "RBFPolicy",
    "Trajectory",
    "make_policy",
]
