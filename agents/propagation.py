"""Analytic multi-target trajectory prediction (``../shared/design/MATH.md`` section 7).

From ``x_t ~ N(m, S)`` one step is a chain of the transforms of :mod:`spmt_rl.moments`, each joined
to the growing Gaussian ``z`` (so every cross-covariance is kept):

1. ``z = [x; tau - x]`` (Eq. 11, :func:`state_target_joint`);
2. ``[sin, cos]`` of the angles of both halves (:func:`trig_moments`);
3. the policy on its input features (:class:`PolicyFeatures`) -> pre-squash controls ``v``;
4. ``u = u_max sin(v)`` (:func:`sin_moments`);
5. the GP on ``[x (angles as sin/cos), u]`` -> state difference ``delta`` (full GP moment matching);
6. ``m' = m + E[delta]``, ``S' = S + V_delta + cov[x, delta] + cov[x, delta]^T``.

The expected cost of ``x_{t+1}`` (``t = 0..H-1``; the start state's cost is excluded, as in PILCO) is
the saturating cost on the augmented state with the target's mean as centre. All training targets
are one leading batch dimension; there is no Python loop over targets or data.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from spmt_rl.moments import (
    GPFactors,
    cross_cov,
    gp_moments_from_factors,
    join,
    marginal,
    saturating_cost,
    state_target_joint,
    trig_moments,
)
from spmt_rl.spec import GoalEnvSpec

from .policies import Policy, squash_moments

__all__ = ["Propagator", "Trajectory"]

_DT = torch.float64


@dataclass
class Trajectory:
    """Predicted state and cost distributions for ``B`` targets over ``H`` steps.

    Attributes:
        means: `(B, H + 1, D)` state means, ``t = 0..H``.
        covs: `(B, H + 1, D, D)` state covariances.
        cost_means: `(B, H)` expected costs of ``x_1..x_H``.
        cost_vars: `(B, H)` variances of those costs.
    """

    means: Tensor
    covs: Tensor
    cost_means: Tensor
    cost_vars: Tensor

    def detach(self) -> Trajectory:
        return Trajectory(*(t.detach() for t in (self.means, self.covs, self.cost_means, self.cost_vars)))


class Propagator:
    """Moment-matching rollout of a policy through a GP dynamics model, for a batch of targets.

    Args:
        spec: the environment's description (state layout, angles, cost).
        policy: the policy (its parameters receive gradients through :meth:`__call__`).
        factors: GP factors of the dynamics model (``support (N, D_gp)``, ...), with ``inv_kernel``.
        target_cov: `(D, D)` target covariance ``Xi`` in state space (zeros allowed).
        horizon: ``H`` steps.
    """

    def __init__(
        self, spec: GoalEnvSpec, policy: Policy, factors: GPFactors, target_cov: Tensor, horizon: int
    ):
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        if factors.inv_kernel is None:
            raise ValueError("the dynamics GP's factors need inv_kernel (model uncertainty)")
        D, F, A = spec.state_dim, spec.action_dim, len(spec.angle_dims)
        self.spec, self.policy, self.factors, self.horizon = spec, policy, factors, int(horizon)
        self.target_cov = torch.as_tensor(target_cov, dtype=_DT)
        if self.target_cov.shape != (D, D):
            raise ValueError(f"target_cov must be ({D}, {D}), got {tuple(self.target_cov.shape)}")
        ang, plain = list(spec.angle_dims), list(spec.non_angle_dims)
        if factors.support.shape[-1] != len(plain) + 2 * A + F:
            raise ValueError(
                f"GP support has {factors.support.shape[-1]} input dims; expected {len(plain) + 2 * A + F} "
                "(state with angles as sin/cos, then the controls)"
            )
        # z1 = [x (D), tau - x (D)]; z2 = z1 + [sin, cos] of angles of x then of tau - x (4A)
        self._trig_idx = ang + [D + a for a in ang]
        trig_x = [2 * D + j for j in range(2 * A)]
        trig_d = [2 * D + 2 * A + j for j in range(2 * A)]
        self._policy_idx = plain + trig_x + [D + i for i in plain] + trig_d
        z2 = 2 * D + 4 * A
        self._v_idx = list(range(z2, z2 + F))  # pre-squash controls, z3 = z2 + F
        u_idx = list(range(z2 + F, z2 + 2 * F))  # controls, z4 = z3 + F
        self._gp_idx = plain + trig_x + u_idx
        self._ang = ang
        self._cost_weight = torch.tensor(spec.cost_weight, dtype=_DT) / spec.cost_width**2

    def _augment(self, m: Tensor, S: Tensor) -> tuple[Tensor, Tensor]:
        """Gaussian of the augmented state ``[x, sin/cos of angles]``."""
        if not self._ang:
            return m, S
        Mt, Vt, Jt = trig_moments(m, S, self._ang, solved_cross=True, validate=False)
        return join(m, S, Mt, Vt, Jt, validate=False)

    def step(self, m: Tensor, S: Tensor, xi: Tensor) -> tuple[Tensor, Tensor]:
        """One step: ``x_t ~ N(m (B, D), S (B, D, D))``, targets ``xi (B, D)`` -> ``x_{t+1}``."""
        D = self.spec.state_dim
        z, Z, _ = state_target_joint(m, S, xi, self.target_cov, solved_cross=True, validate=False)
        if self._trig_idx:
            Mt, Vt, Jt = trig_moments(z, Z, self._trig_idx, solved_cross=True, validate=False)
            z, Z = join(z, Z, Mt, Vt, Jt, validate=False)
        pm, pS = marginal(z, Z, self._policy_idx)
        Mv, Vv, Jv = self.policy.pre_squash_moments(pm, pS)
        z, Z = join(z, Z, Mv, Vv, Jv, self._policy_idx, validate=False)
        vm, vS = marginal(z, Z, self._v_idx)
        Mu, Vu, Ju = squash_moments(vm, vS, self.policy.u_max)
        z, Z = join(z, Z, Mu, Vu, Ju, self._v_idx, validate=False)
        gm, gS = marginal(z, Z, self._gp_idx)
        f = self.factors
        Md, Vd, Jd = gp_moments_from_factors(
            gm,
            gS,
            f.support,
            f.beta,
            f.lengthscales,
            f.signal_var,
            f.inv_kernel,
            solved_cross=True,
            validate=False,
        )
        C = cross_cov(Z, Jd, self._gp_idx)[..., :D, :]  # cov[x, delta]
        S_next = S + Vd + C + C.mT
        return m + Md, 0.5 * (S_next + S_next.mT)

    def cost_centre(self, target_states: Tensor) -> Tensor:
        """The cost's centre: augmented target states `(B, D + 2A)` from state-space targets `(B, D)`."""
        return torch.tensor(self.spec.augment(target_states.detach().cpu().numpy()), dtype=_DT)

    def cost(self, m: Tensor, S: Tensor, centre: Tensor) -> tuple[Tensor, Tensor]:
        """Expected saturating cost and its variance `(B,)` at ``x ~ N(m, S)`` (centre from :meth:`cost_centre`)."""
        am, aS = self._augment(m, S)
        ec, vc, _ = saturating_cost(am, aS, centre, self._cost_weight, validate=False)
        return ec, vc

    def __call__(self, start_mean: Tensor, start_cov: Tensor, target_states: Tensor) -> Trajectory:
        """Predict ``H`` steps from ``x_0 ~ N(start_mean (D,), start_cov (D, D))`` for targets `(B, D)`."""
        xi = torch.as_tensor(target_states, dtype=_DT)
        B, D = xi.shape
        m = torch.tensor(start_mean, dtype=_DT).expand(B, D)
        S = torch.tensor(start_cov, dtype=_DT).expand(B, D, D)
        centre = self.cost_centre(xi)
        means, covs, ecs, vcs = [m], [S], [], []
        for _ in range(self.horizon):
            m, S = self.step(m, S, xi)
            ec, vc = self.cost(m, S, centre)
            means.append(m)
            covs.append(S)
            ecs.append(ec)
            vcs.append(vc)
        return Trajectory(
            torch.stack(means, 1), torch.stack(covs, 1), torch.stack(ecs, 1), torch.stack(vcs, 1)
        )
