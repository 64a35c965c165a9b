"""Target-conditioned policies: ``u = u_max * squash(pi(p; theta))`` on the policy input ``p``.

The squash is ``sin`` (the default) or PILCO's ``gSat``, ``(9 sin v + sin 3v) / 8``
(``squash="sat"``): both are bounded by ``u_max``; ``gSat`` is flatter near its peaks.

The policy input is built from the state ``x`` and the target ``tau`` (both in state space, Eq. 11)
by :class:`PolicyFeatures`: the non-angle dimensions of ``x``, ``[sin, cos]`` of its angles, then the
same for ``tau - x``, leaving out the command dimensions there (:attr:`GoalEnvSpec.command_names
<spmt_rl.spec.GoalEnvSpec.command_names>`: a target says nothing about them, and the first half has them
already). For the cart-pole that is
``(x, x_dot, theta_dot, sin t, cos t, dx, dx_dot, dtheta_dot, sin dt, cos dt)`` with ``d. = tau. - x.``.

Three policies: :class:`RBFPolicy` (PILCO's ``conGP``), :class:`AffinePolicy` (the paper's section 5.2)
and :class:`FeedbackPolicy` (linear feedback on the cost's residual, with no offset). Each is named once,
in :data:`POLICY_ALIASES`; :func:`register_policy` adds a class of one's own under a name of its own, and
the agent's ``policy=`` setting takes any registered name.

Each policy gives its pre-squash output's moments for a Gaussian input (the ``(M, V, S^{-1}C)``
contract of :mod:`spmt_rl.moments`), and its deterministic value for real rollouts; the squash is
applied by the caller (:meth:`Policy.squash_core` in the propagation, :meth:`Policy.act` in rollouts).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from gpytorch.constraints import Positive
from torch import Tensor, nn

from spmt_rl.moments import affine_moments, gp_moments_prepared, prepare_gp
from spmt_rl.moments.transforms import sat_core, sin_core
from spmt_rl.spec import GoalEnvSpec

__all__ = ["POLICY_ALIASES", "AffinePolicy", "FeedbackPolicy", "Policy", "PolicyFeatures", "RBFPolicy",
           "check_feedback", "check_increment", "cost_residual_map", "make_policy", "policy_class", "register_policy"]

_DT = torch.float64


def _gsat(v: Tensor) -> Tensor:
    return (9 * torch.sin(v) + torch.sin(3 * v)) / 8


#: name -> (the map applied to a point, the moments kernel ``core(mi, sii, scale)``)
_SQUASH = {"sin": (torch.sin, sin_core), "sat": (_gsat, sat_core)}
SQUASHES = tuple(_SQUASH)


class PolicyFeatures:
    """The layout of the policy input for an environment (named, from its :class:`GoalEnvSpec`).

    Attributes:
        names: names of the ``P`` policy-input dimensions.
        angle_dims: indices of the angles in the state.
        plain_dims: indices of the non-angle state dimensions.
        plain_diff_dims: the non-angle dimensions of the ``tau - x`` half (the command dimensions left out).
    """

    def __init__(self, spec: GoalEnvSpec):
        self.spec = spec
        self.angle_dims = tuple(spec.angle_dims)
        self.plain_dims = tuple(spec.non_angle_dims)
        self.plain_diff_dims = tuple(i for i in self.plain_dims if i not in spec.command_dims)
        trig = [f"{f}({spec.state_names[i]})" for i in self.angle_dims for f in ("sin", "cos")]
        diff = [spec.state_names[i] for i in self.plain_diff_dims] + trig
        self.names = tuple([spec.state_names[i] for i in self.plain_dims] + trig) + tuple(f"d_{n}" for n in diff)

    @property
    def dim(self) -> int:
        return len(self.names)

    def _half(self, z: Tensor, plain: tuple[int, ...]) -> Tensor:
        ang = z[..., list(self.angle_dims)]
        trig = torch.stack([torch.sin(ang), torch.cos(ang)], -1).flatten(-2)
        return torch.cat([z[..., list(plain)], trig], -1)

    def __call__(self, state: Tensor, target_state: Tensor) -> Tensor:
        """Policy inputs `(..., P)` from states `(..., D)` and state-space targets `(..., D)`."""
        return torch.cat([self._half(state, self.plain_dims),
                          self._half(target_state - state, self.plain_diff_dims)], -1)


def check_increment(increment, spec: GoalEnvSpec, name: str = "increment") -> float | None:
    """The step bound of an incremental policy (:class:`Policy`) as a float, or None; ``ValueError`` naming
    ``name`` for a value that is not a positive finite number, or where the state holds no command per action."""
    if increment is None:
        return None
    if isinstance(increment, bool) or not isinstance(increment, int | float | np.integer | np.floating) \
            or not 0 < float(increment) < float("inf"):
        raise ValueError(f"{name} must be a positive finite number or None, got {increment!r}")
    if len(spec.command_dims) != spec.action_dim:
        raise ValueError(f"{name} needs the last command in the env's state (its spec's command_names, one per "
                         "action); this state has none")
    return float(increment)


class Policy(nn.Module):
    """Base class: a map from the policy input `(..., P)` to pre-squash controls `(..., F)`.

    With ``increment=s`` the policy moves the last command instead of setting the control:
    ``u = c + s u_max squash(v)``, where ``c`` is the state's command dims (:attr:`GoalEnvSpec.command_names
    <spmt_rl.spec.GoalEnvSpec.command_names>`, in the order of the actions). At ``squash(v) = 0`` it holds
    still, so its fixed point is where ``v = 0``; :class:`FeedbackPolicy` puts that where the cost is zero,
    for every target, so it can extrapolate past the training targets. The sum is linear,
    so the moment matching stays exact; the env clips ``u`` to ``[-u_max, u_max]`` and :meth:`act` does the
    same, which the prediction does not know (it matters only where the command leaves the action range).

    A subclass implements :meth:`pre_squash` and :meth:`moments_fn`; :meth:`build` (how the agent makes a
    new one), :meth:`check_spec` (where it cannot act) and :meth:`fit_state` (a checkpoint's sizes) have
    defaults. :func:`register_policy` names it for the agent.
    """

    #: whether two new policies of this class differ (random parameters); the agent's beam of policies
    #: needs that, since members that start alike stay alike
    random_start: bool = False

    def __init__(self, features: PolicyFeatures, *, squash: str = "sin", increment: float | None = None,
                 device=None):
        super().__init__()
        if squash not in SQUASHES:
            raise ValueError(f"unknown squash {squash!r}; choose one of {SQUASHES}")
        self.features = features
        self.squash = squash
        spec = features.spec
        self.register_buffer("u_max", torch.tensor(spec.action_bound, dtype=_DT, device=device))
        self.input_dim, self.output_dim = features.dim, spec.action_dim
        self.increment = check_increment(increment, spec)
        self.command_dims = tuple(spec.command_dims)

    @classmethod
    def build(cls, features: PolicyFeatures, *, num_basis: int, centre_samples: Tensor,
              generator: torch.Generator | None, squash: str, increment: float | None, device) -> Policy:
        """A new policy for the agent: ``centre_samples`` `(>= num_basis, P)` are policy inputs at states drawn
        from the start distribution (for policies that place something there, the RBF's centres); the
        default ignores them and ``num_basis``."""
        return cls(features, generator=generator, squash=squash, increment=increment, device=device)

    @classmethod
    def check_spec(cls, spec: GoalEnvSpec) -> None:
        """``ValueError`` where this policy cannot act on ``spec`` (called when an agent is configured)."""

    def fit_state(self, state: dict[str, Tensor], name: str) -> None:
        """Resize to a checkpoint's tensors ``state`` before they are loaded (default: nothing; the RBF
        policy takes its number of centres from them). ``ValueError`` naming ``name`` where they cannot fit."""

    @property
    def output_scale(self) -> Tensor:
        """`(F,)` the bound of the squashed output: ``u_max``, or ``increment * u_max`` for an incremental policy."""
        return self.u_max if self.increment is None else self.increment * self.u_max

    def pre_squash(self, p: Tensor) -> Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def pre_squash_moments(self, mean: Tensor, cov: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``(M, V, S^{-1}C)`` of the pre-squash output at ``p ~ N(mean (..., P), cov (..., P, P))``."""
        return self.moments_fn()(mean, cov)

    def moments_fn(self) -> Callable[[Tensor, Tensor], tuple[Tensor, Tensor, Tensor]]:
        """:meth:`pre_squash_moments` with everything that depends only on the parameters computed
        now, for the many calls of one prediction (differentiable: gradients flow to the parameters)."""
        raise NotImplementedError  # pragma: no cover - abstract

    def act(self, state: Tensor, target_state: Tensor) -> Tensor:
        """Deterministic controls `(..., F)` in ``[-u_max, u_max]`` for states and targets `(..., D)`."""
        out = self.output_scale * _SQUASH[self.squash][0](self.pre_squash(self.features(state, target_state)))
        if self.increment is None:
            return out
        return torch.clamp(state[..., list(self.command_dims)] + out, -self.u_max, self.u_max)

    def squash_core(self, mi: Tensor, sii: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """The squash's ``(M, V, diagonal of E[dy/dv])`` for ``v ~ N(mi (..., F), sii (..., F, F))`` (no checks):
        of the control, or for an incremental policy of its step ``y = increment u_max squash(v)``."""
        return _SQUASH[self.squash][1](mi, sii, self.output_scale)


def _affine_moments_fn(A: Tensor, b: Tensor) -> Callable[[Tensor, Tensor], tuple[Tensor, Tensor, Tensor]]:
    """The ``(M, V, S^{-1}C)`` of ``v = A p + b`` as a function of the input's moments (the linear policies')."""
    return lambda mean, cov: affine_moments(mean, cov, A, b, solved_cross=True, validate=False)


class AffinePolicy(Policy):
    """``v = A p + b`` (paper section 5.2); ``A: (F, P)``, ``b: (F,)``, both initialised to ``init_scale * N(0, 1)``."""

    def __init__(self, features: PolicyFeatures, *, init_scale: float = 0.0, generator=None, squash: str = "sin",
                 increment: float | None = None, device=None):
        super().__init__(features, squash=squash, increment=increment, device=device)
        F, P = self.output_dim, self.input_dim
        self.A = nn.Parameter(init_scale * torch.randn(F, P, generator=generator, dtype=_DT, device=device))
        self.b = nn.Parameter(init_scale * torch.randn(F, generator=generator, dtype=_DT, device=device))

    def pre_squash(self, p: Tensor) -> Tensor:
        return p @ self.A.T + self.b

    def moments_fn(self):
        return _affine_moments_fn(self.A, self.b)


def check_feedback(spec: GoalEnvSpec) -> None:
    """``ValueError`` where :class:`FeedbackPolicy` cannot act on ``spec``: a state with angles (their cost
    residual is not linear in the state), or a cost that weighs nothing."""
    if spec.angle_dims:
        raise ValueError(f"the feedback policy needs a state without angles (its cost residual is linear in the "
                         f"state), this one has {spec.angle_names}")
    if not np.any(spec.cost_weight):
        raise ValueError("the feedback policy needs a cost that weighs some state dimension; this cost_weight is zero")


def cost_residual_map(features: PolicyFeatures) -> tuple[np.ndarray, np.ndarray]:
    """``(E (R, P), e (R,))`` with ``E p + e = L (tau_s - x)`` for the policy input ``p`` of a state ``x``
    and a state-space target ``tau_s``: the cost's residual, whose squared norm is the saturating cost's
    exponent times ``cost_width^2``. ``L (R, D)`` holds the eigenvectors of the spec's cost weight ``W`` with
    non-zero eigenvalues, scaled by their square roots, so that ``L^T L = W``.

    The ``tau - x`` half of ``p`` holds ``tau_s - x`` on the non-command dims; on the command dims the
    target is the spec's ``target_offset`` and ``x`` is read from the first half.
    """
    spec = features.spec
    check_feedback(spec)
    D, P = spec.state_dim, features.dim
    lam, Q = np.linalg.eigh(spec.cost_weight)
    keep = lam > 1e-12 * lam.max()
    L = np.sqrt(lam[keep])[:, None] * Q[:, keep].T  # (R, D)
    M, m = np.zeros((D, P)), np.zeros(D)  # tau_s - x = M p + m
    half = len(features.plain_dims)
    for j, i in enumerate(features.plain_diff_dims):
        M[i, half + j] = 1.0
    for i in spec.command_dims:
        M[i, features.plain_dims.index(i)] = -1.0
        m[i] = spec.target_offset[i]
    return L @ M, L @ m


class FeedbackPolicy(Policy):
    """Error feedback on the cost's residual: ``v = K r``, ``r = L (tau_s - x)`` with ``L^T L`` the spec's
    cost weight (:func:`cost_residual_map`); ``K: (F, R)``, initialised to ``init_scale * N(0, 1)``.

    ``v`` is zero exactly where the cost is zero, ``r = 0``, whatever the target. As an incremental policy
    (``increment=s``: ``u = c + s u_max squash(K r)``) it is an integral controller, whose rest points
    are where ``K r = 0``: at the target itself (``r = 0``, for ``K`` of full column rank), the training
    targets and every other one alike, wherever the loop is stable and the target reachable. Errors that
    the model does not know, such as a servo's calibration, are then corrected from the observed state.
    It is an affine map of the policy input (``A = K E``, ``b = K e``), so its moments are exact.
    Needs a state without angles (:func:`check_feedback`).
    """

    @classmethod
    def check_spec(cls, spec: GoalEnvSpec) -> None:
        check_feedback(spec)

    def __init__(self, features: PolicyFeatures, *, init_scale: float = 0.0, generator=None, squash: str = "sin",
                 increment: float | None = None, device=None):
        super().__init__(features, squash=squash, increment=increment, device=device)
        E, e = cost_residual_map(features)
        self.register_buffer("residual_map", torch.as_tensor(E, dtype=_DT, device=device))
        self.register_buffer("residual_offset", torch.as_tensor(e, dtype=_DT, device=device))
        self.K = nn.Parameter(init_scale * torch.randn(self.output_dim, E.shape[0], generator=generator,
                                                       dtype=_DT, device=device))  # fmt: skip

    @property
    def residual_dim(self) -> int:
        """``R``: the rank of the cost weight."""
        return self.residual_map.shape[0]

    def residual(self, p: Tensor) -> Tensor:
        """The cost residual `(..., R)` at policy inputs `(..., P)`."""
        return p @ self.residual_map.T + self.residual_offset

    def pre_squash(self, p: Tensor) -> Tensor:
        return self.residual(p) @ self.K.T

    def moments_fn(self):
        return _affine_moments_fn(self.K @ self.residual_map, self.K @ self.residual_offset)


class RBFPolicy(Policy):
    """RBF network: the mean of a deterministic GP, PILCO's ``conGP``.

    ``v_f(p) = sum_k beta_fk exp(-1/2 |(p - c_k) / l|^2)`` with ``beta_f = (K + n^2 I)^{-1} y_f``, where
    the centres ``c: (K, P)``, pseudo-targets ``y: (K, F)`` and the shared lengthscales ``l: (P,)`` are
    the parameters; signal variance 1 and ``n^2 = 1e-4`` (``n = 0.01``) as in PILCO. The lengthscales
    are constrained positive the GPyTorch way (``raw_lengthscale`` + ``Positive()`` + property).
    """

    random_start = True

    def __init__(
        self,
        features: PolicyFeatures,
        centres: Tensor,
        *,
        lengthscale: Tensor | None = None,
        target_scale: float = 0.1,
        generator=None,
        squash: str = "sin",
        increment: float | None = None,
    ):
        centres = torch.as_tensor(centres, dtype=_DT)
        device = centres.device
        super().__init__(features, squash=squash, increment=increment, device=device)
        if centres.ndim != 2 or centres.shape[1] != self.input_dim:
            raise ValueError(f"centres must be (K, {self.input_dim}), got {tuple(centres.shape)}")
        K = centres.shape[0]
        self.centres = nn.Parameter(centres.clone())
        self.targets = nn.Parameter(
            target_scale * torch.randn(K, self.output_dim, generator=generator, dtype=_DT, device=device)
        )
        self.lengthscale_constraint = Positive()
        ell = (
            torch.ones(self.input_dim, dtype=_DT, device=device)
            if lengthscale is None
            else torch.as_tensor(lengthscale, dtype=_DT, device=device)
        )
        self.raw_lengthscale = nn.Parameter(self.lengthscale_constraint.inverse_transform(ell.clone()))
        self.noise_var = 1e-4

    @property
    def lengthscale(self) -> Tensor:
        """`(P,)` lengthscales, shared by all outputs."""
        return self.lengthscale_constraint.transform(self.raw_lengthscale)

    @property
    def num_basis(self) -> int:
        return self.centres.shape[0]

    @classmethod
    def build(cls, features, *, num_basis, centre_samples, generator, squash, increment, device) -> RBFPolicy:
        """``num_basis`` centres drawn from ``centre_samples`` (on their device), lengthscales 0.7 on the
        sin/cos inputs and 1 elsewhere."""
        if centre_samples is None or centre_samples.shape[0] < num_basis:
            raise ValueError(f"the RBF policy needs at least num_basis = {num_basis} centre samples")
        dev = centre_samples.device
        idx = torch.randperm(centre_samples.shape[0], generator=generator, device=dev)[:num_basis]
        names = features.names
        ell = torch.tensor([0.7 if n.startswith(("sin(", "cos(", "d_sin(", "d_cos(")) else 1.0 for n in names],
                           dtype=_DT, device=dev)  # fmt: skip
        return cls(features, centre_samples[idx], lengthscale=ell, generator=generator, squash=squash,
                   increment=increment)

    def fit_state(self, state, name):
        P, F = self.input_dim, self.output_dim
        c, t = state.get("centres"), state.get("targets")
        if c is None or t is None or c.ndim != 2 or c.shape[1] != P or tuple(t.shape) != (c.shape[0], F):
            raise ValueError(f"the checkpoint's RBF {name} needs centres (K, {P}) and targets (K, {F}), got "
                             f"{None if c is None else tuple(c.shape)} and {None if t is None else tuple(t.shape)}")
        self.centres.data = torch.zeros_like(c, device=self.centres.device)
        self.targets.data = torch.zeros_like(t, device=self.targets.device)

    def _beta(self, ell: Tensor) -> Tensor:
        c = self.centres / ell
        d2 = (c[:, None] - c[None]).square().sum(-1)
        K = torch.exp(-0.5 * d2) + self.noise_var * torch.eye(self.num_basis, dtype=_DT, device=c.device)
        L = torch.linalg.cholesky(K)
        return torch.cholesky_solve(self.targets, L).T  # (F, K)

    def pre_squash(self, p: Tensor) -> Tensor:
        ell = self.lengthscale
        beta = self._beta(ell)
        d2 = ((p[..., None, :] - self.centres) / ell).square().sum(-1)  # (..., K)
        return torch.exp(-0.5 * d2) @ beta.T

    def moments_fn(self):
        ell = self.lengthscale
        F = self.output_dim
        ones = torch.ones(F, dtype=_DT, device=ell.device)
        gp = prepare_gp(self.centres, self._beta(ell), ell.expand(F, -1), ones, validate=False)
        return lambda mean, cov: gp_moments_prepared(mean, cov, gp, solved_cross=True)


#: the one place a policy is named: name -> class (the agent's ``policy=`` setting)
POLICY_ALIASES: dict[str, type[Policy]] = {"rbf": RBFPolicy, "affine": AffinePolicy, "feedback": FeedbackPolicy}


def register_policy(name: str, cls: type[Policy]) -> None:
    """Name a policy class of one's own for the agent (``SPMTPILCO(env, ..., policy=name)``).

    Raises:
        TypeError: ``cls`` is not a :class:`Policy` subclass.
        ValueError: ``name`` is not a non-empty string, or names another class already.
    """
    if not (isinstance(cls, type) and issubclass(cls, Policy)):
        raise TypeError(f"a policy class must subclass spmt_rl.agents.policies.Policy, got {cls!r}")
    if not isinstance(name, str) or not name:
        raise ValueError(f"a policy name must be a non-empty string, got {name!r}")
    if POLICY_ALIASES.get(name, cls) is not cls:
        raise ValueError(f"the policy name {name!r} is taken by {POLICY_ALIASES[name].__name__}")
    POLICY_ALIASES[name] = cls


def policy_class(name: str) -> type[Policy]:
    """The policy class registered as ``name``; ``ValueError`` naming the choices for an unknown one."""
    try:
        return POLICY_ALIASES[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown policy {name!r}; choose one of {tuple(POLICY_ALIASES)}") from None


def make_policy(
    kind: str, features: PolicyFeatures, *, num_basis: int = 100, centre_samples: Tensor | None = None,
    generator: torch.Generator | None = None, squash: str = "sin", increment: float | None = None, device=None,
) -> Policy:  # fmt: skip
    """A new policy of the class registered as ``kind`` (:data:`POLICY_ALIASES`), through its
    :meth:`Policy.build`: for ``"rbf"``, ``num_basis`` centres from ``centre_samples (>= K, P)``, on their
    device; the others on ``device``. With the squash ``"sin"`` or ``"sat"``, setting the control or, with
    ``increment``, moving the last command (:class:`Policy`)."""
    return policy_class(kind).build(features, num_basis=num_basis, centre_samples=centre_samples,
                                    generator=generator, squash=squash, increment=increment, device=device)
