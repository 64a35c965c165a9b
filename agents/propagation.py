"""Analytic multi-target trajectory prediction (the guide's moment-matching page, "one step").

From ``x_t ~ N(m, S)`` one step is a chain of the transforms of :mod:`spmt_rl.moments`, each joined
to the growing Gaussian ``z`` (so every cross-covariance is kept):

1. ``z = [x; tau - x]`` (Eq. 11, :func:`state_target_joint`);
2. ``[sin, cos]`` of the angles of both halves (:func:`trig_moments`);
3. the policy on its input features (:class:`PolicyFeatures`) -> pre-squash controls ``v``;
4. ``u = u_max squash(v)`` (:meth:`Policy.squash_core`: ``sin`` or PILCO's ``gSat``); for an incremental
   policy ``y = increment u_max squash(v)``, then the linear ``u = x_c + y`` on the command dims ``x_c``;
5. the GP on ``[x (angles as sin/cos), u]`` -> state difference ``delta`` (full GP moment matching);
6. ``m' = m + E[delta]``, ``S' = S + V_delta + cov[x, delta] + cov[x, delta]^T``.

Where the state has command dimensions (:attr:`GoalEnvSpec.command_names
<spmt_rl.spec.GoalEnvSpec.command_names>`, the last applied control), the GP predicts the other
dimensions only, and step 6 is the linear map ``x'_m = x_m + delta``, ``x'_c = u`` of the joint Gaussian
of ``[x, u, delta]``: exact, with every cross-covariance kept (``cov[u, delta]`` from the GP's solved
cross, like ``cov[x, delta]``).

The expected cost of ``x_{t+1}`` (``t = 0..H-1``; the start state's cost is excluded, as in PILCO) is
the saturating cost on the augmented state with the target's mean as centre. With ``target_offsets``
(an approach schedule), step ``t`` aims at ``tau + o_t``: the policy's target and the cost centre of
``x_{t+1}`` both move by ``o_t`` (a constant per step, so every formula stays exact). All training targets
are one leading batch dimension; there is no Python loop over targets or data.

Speed (``benchmarks/bench_propagation.py``): the step is written against the transforms'
unchecked kernels (:func:`~spmt_rl.moments.transforms.trig_core`, ``sin_core`` or ``sat_core``, the prepared GP) with
the index tensors built once, and every cross-covariance a transform adds is formed directly from its
sparse solved cross (a column selection times the expected Jacobian) rather than through a general
``join``. The dynamics GP is prepared once per :class:`Propagator`, the policy once per prediction.
The ``[x, sin/cos]`` Gaussian that the step builds for the policy also gives the cost of ``x_t``,
so the angles' moments are computed once per step. ``tests/test_propagation.py`` checks this step
against the plain composition of the public transforms and against Monte Carlo.

Compiled (``compile=True``): the step runs through ``torch.compile`` (forward and backward), which fuses its
few hundred small operations into a handful of generated loops around the C++ GP kernels, called from
inductor's C++ wrapper (its speed against the eager step is measured in ``docs/results/benchmarks.md``).
The first evaluation in a process compiles, once per distinct set of shapes (a C++ compiler is needed);
the support size ``N`` is marked dynamic, so one compilation serves every dynamics model of a run and the
generated code does not depend on which ``N`` came first (a resumed run computes as the original). The
compiled step agrees with the eager one to rounding (fusion reorders sums), not bitwise. Where compiling
fails, one warning is logged and the eager step runs.
"""

from __future__ import annotations

import contextlib
import functools
import logging
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from spmt_rl.moments import GPFactors, gp_moments_prepared, prepare_gp
from spmt_rl.moments.gp import mark_support_dynamic
from spmt_rl.moments.transforms import _saturating_core, trig_core
from spmt_rl.spec import GoalEnvSpec

from .policies import Policy

__all__ = ["Propagator", "Trajectory"]

_DT = torch.float64
_log = logging.getLogger(__name__)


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


def _as_f64(x, device: torch.device) -> Tensor:
    if isinstance(x, Tensor):
        return x.to(dtype=_DT, device=device)
    return torch.tensor(np.asarray(x, dtype=np.float64), device=device)


class Propagator:
    """Moment-matching rollout of a policy through a GP dynamics model, for a batch of targets.

    Args:
        spec: the environment's description (state layout, angles, cost).
        policy: the policy (its parameters receive gradients through :meth:`__call__`).
        factors: GP factors of the dynamics model (``support (N, D_gp)``, ...), with ``inv_kernel``;
            treated as constants (prepared once here). Their device is the propagation's.
        target_cov: `(D, D)` target covariance ``Xi`` in state space, float64 and exactly symmetric, as
            :meth:`GoalEnvSpec.check_target_cov <spmt_rl.spec.GoalEnvSpec.check_target_cov>` returns it
            (zeros allowed). It is not checked again here.
        horizon: ``H`` steps.
        compile: run the steps of :meth:`__call__` through ``torch.compile`` (see the module docstring).
        target_offsets: `(H, D)` state-space offsets added to the targets at each step (the agent's
            approach schedule), or None (the targets stay put).
    """

    def __init__(
        self, spec: GoalEnvSpec, policy: Policy, factors: GPFactors, target_cov: Tensor, horizon: int,
        compile: bool = False, target_offsets: Tensor | None = None,
    ):
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        if factors.inv_kernel is None:
            raise ValueError("the dynamics GP's factors need inv_kernel (model uncertainty)")
        D, F, A = spec.state_dim, spec.action_dim, len(spec.angle_dims)
        self.spec, self.policy, self.factors, self.horizon = spec, policy, factors, int(horizon)
        self.device = dev = factors.support.device
        self.target_cov = torch.as_tensor(target_cov, dtype=_DT, device=dev)
        ang, plain = list(spec.angle_dims), list(spec.non_angle_dims)
        if factors.support.shape[-1] != len(plain) + 2 * A + F:
            raise ValueError(
                f"GP support has {factors.support.shape[-1]} input dims; expected {len(plain) + 2 * A + F} "
                "(state with angles as sin/cos, then the controls)"
            )
        modelled, commands = list(spec.modelled_dims), list(spec.command_dims)
        if factors.beta.shape[-2] != len(modelled):
            raise ValueError(f"GP has {factors.beta.shape[-2]} outputs; expected {len(modelled)} (the state dims "
                             f"{[spec.state_names[i] for i in modelled]} it predicts)")
        self.gp = prepare_gp(*(t.detach() if t is not None else None for t in factors), validate=True)
        self.target_offsets = None
        if target_offsets is not None:
            off = torch.as_tensor(target_offsets, dtype=_DT, device=dev)
            if off.shape != (self.horizon, D) or not bool(torch.isfinite(off).all()):
                raise ValueError(f"target_offsets must be finite, of shape ({self.horizon}, {D}); "
                                 f"got {tuple(off.shape)}")
            self.target_offsets = off
        self.compile = bool(compile)
        if self.compile:  # one compiled graph for every support size N (see the module docstring)
            mark_support_dynamic(self.gp)

        def ix(idx):
            return torch.tensor(idx, dtype=torch.long, device=dev)

        # z = [x (D), tau - x (D), trig of x's angles (2A), trig of (tau - x)'s angles (2A), v (F), u (F)], or for
        # an incremental policy [..., v (F), y (F), u (F)] with u = x_c + y
        self._trig_idx = ix(ang + [D + a for a in ang])
        self._trig_sq = (self._trig_idx[:, None], self._trig_idx[None, :])
        self._trig_rep = self._trig_idx.repeat_interleave(2)  # the input angle of each trig output
        trig_x = [2 * D + j for j in range(2 * A)]
        trig_d = [2 * D + 2 * A + j for j in range(2 * A)]
        self._policy_idx = ix(plain + trig_x + [D + i for i in policy.features.plain_diff_dims] + trig_d)
        z2 = 2 * D + 4 * A
        self._v_idx = ix(list(range(z2, z2 + F)))  # pre-squash controls
        self._increment = policy.increment is not None
        if self._increment:
            self._c_idx = ix(list(policy.command_dims))
            self._y_idx = ix(list(range(z2 + F, z2 + 2 * F)))
            cy = torch.cat([self._c_idx, self._y_idx])
            self._cy_sq = (cy[:, None], cy[None])
        u0 = z2 + (2 if self._increment else 1) * F  # the controls' first row in z
        self._gp_idx = ix(plain + trig_x + list(range(u0, u0 + F)))
        # with command dims: x' = L [x; u; delta], L (D, D + F + E) adding delta to the modelled dims and
        # copying u into the command dims; [x; u] are z's rows _xu_idx
        self._commands = bool(commands)
        if self._commands:
            E = len(modelled)
            L = torch.zeros(D, D + F + E, dtype=_DT, device=dev)
            L[modelled, modelled] = 1.0
            L[modelled, [D + F + j for j in range(E)]] = 1.0
            L[commands, [D + j for j in range(F)]] = 1.0
            self._next_map = L
            self._xu_idx = ix(list(range(D)) + list(range(u0, u0 + F)))
            self._xu_sq = (self._xu_idx[:, None], self._xu_idx[None, :])
        self._aug_idx = ix(list(range(D)) + trig_x)  # the augmented state [x, sin/cos of x's angles]
        self._ang = ix(ang)
        self._v_sq = (self._v_idx[:, None], self._v_idx[None, :])
        self._aug_sq = (self._aug_idx[:, None], self._aug_idx[None, :])
        self._ang_sq = (self._ang[:, None], self._ang[None, :])
        self._ang_rep = self._ang.repeat_interleave(2)
        self._cost_weight = torch.tensor(spec.cost_matrix, dtype=_DT, device=dev)

    @staticmethod
    def _append(z: Tensor, Z: Tensor, M: Tensor, V: Tensor, C: Tensor) -> tuple[Tensor, Tensor]:
        """The joint Gaussian of ``[z; y]`` from ``y``'s mean ``M``, covariance ``V`` and ``C = cov[z, y]``.

        ``V`` must be symmetric: every kernel used here builds it symmetric entry by entry."""
        top = torch.cat([Z, C], -1)
        bottom = torch.cat([C.mT, V], -1)
        return torch.cat([z, M], -1), torch.cat([top, bottom], -2)

    @staticmethod
    def _sub(Z: Tensor, rows: Tensor, cols: Tensor) -> Tensor:
        """``Z[..., rows, :][..., cols]`` in one indexing operation (``rows``: `(K, 1)`, ``cols``: `(1, K')`)."""
        return Z[..., rows, cols]

    def _with_trig(self, z: Tensor, Z: Tensor, idx: Tensor, rep: Tensor, sq) -> tuple[Tensor, Tensor]:
        """Append ``[sin, cos]`` of the angles ``z[idx]`` (``rep``: ``idx`` with each entry twice; ``sq``:
        the index pair of the ``idx x idx`` block)."""
        Mt, Vt, jac = trig_core(z[..., idx], self._sub(Z, *sq))
        return self._append(z, Z, Mt, Vt, Z[..., rep] * jac[..., None, :])

    def _augment(self, m: Tensor, S: Tensor) -> tuple[Tensor, Tensor]:
        """Gaussian of the augmented state ``[x, sin/cos of angles]``."""
        if self._ang.numel() == 0:
            return m, S
        return self._with_trig(m, S, self._ang, self._ang_rep, self._ang_sq)

    def step(self, m: Tensor, S: Tensor, xi: Tensor, policy_moments=None, centre: Tensor | None = None):
        """One step: ``x_t ~ N(m (B, D), S (B, D, D))``, targets ``xi (B, D)`` -> ``x_{t+1}``.

        Args:
            policy_moments: the policy's :meth:`~Policy.moments_fn` (made here when None).
            centre: cost centres (:meth:`cost_centre`); when given, the expected cost of ``x_t`` and its
                variance are returned too.

        Returns:
            ``(m', S')``, or ``(m', S', cost_mean, cost_var)`` with a ``centre``.
        """
        D = self.spec.state_dim
        pol = policy_moments or self.policy.moments_fn()
        # z = [x; tau - x] (Eq. 11), x and tau independent
        z = torch.cat([m, xi - m], -1)
        Z = torch.cat([torch.cat([S, -S], -1), torch.cat([-S, S + self.target_cov], -1)], -2)
        if self._trig_idx.numel():
            z, Z = self._with_trig(z, Z, self._trig_idx, self._trig_rep, self._trig_sq)
        out = ()
        if centre is not None:
            ai = self._aug_idx
            ec, vc, _ = _saturating_core(z[..., ai], self._sub(Z, *self._aug_sq), centre, self._cost_weight, True)
            out = (ec, vc)
        pi, vi, gi = self._policy_idx, self._v_idx, self._gp_idx
        Zp = Z[..., pi]  # (B, z, P)
        Mv, Vv, Jv = pol(z[..., pi], Zp[..., pi, :])
        z, Z = self._append(z, Z, Mv, Vv, Zp @ Jv)
        Mu, Vu, ju = self.policy.squash_core(z[..., vi], self._sub(Z, *self._v_sq))  # u (or y) = scale squash(v)
        z, Z = self._append(z, Z, Mu, Vu, Z[..., vi] * ju[..., None, :])
        if self._increment:  # u = x_c + y
            ci, yi = self._c_idx, self._y_idx
            F = yi.numel()
            Vcy = self._sub(Z, *self._cy_sq)
            Cxy = Vcy[..., :F, F:]  # (exactly symmetric sum, as _append needs)
            Vu = Vcy[..., :F, :F] + Vcy[..., F:, F:] + (Cxy + Cxy.mT)
            z, Z = self._append(z, Z, z[..., ci] + z[..., yi], Vu, Z[..., ci] + Z[..., yi])
        Zg = Z[..., gi]
        Md, Vd, Jd = gp_moments_prepared(z[..., gi], Zg[..., gi, :], self.gp, solved_cross=True)
        if self._commands:
            xu = self._xu_idx
            w, W = self._append(z[..., xu], self._sub(Z, *self._xu_sq), Md, Vd, Zg[..., xu, :] @ Jd)
            L = self._next_map
            S_next = L @ W @ L.mT
            return (w @ L.mT, 0.5 * (S_next + S_next.mT)) + out
        C = Zg[..., :D, :] @ Jd  # cov[x, delta]
        S_next = S + Vd + C + C.mT
        return (m + Md, 0.5 * (S_next + S_next.mT)) + out

    def _step_fn(self):
        """The step :meth:`__call__` runs: :meth:`step`, or with ``compile`` the process's compiled one
        (:func:`_compiled_step`; the eager one where compiling is unavailable)."""
        fn = _compiled_step() if self.compile else None
        return self.step if fn is None else functools.partial(fn, self)

    def cost_centre(self, target_states: Tensor) -> Tensor:
        """The cost's centre: augmented target states `(B, D + 2A)` from state-space targets `(B, D)`."""
        return torch.tensor(self.spec.augment(target_states.detach().cpu().numpy()), dtype=_DT, device=self.device)

    def cost(self, m: Tensor, S: Tensor, centre: Tensor) -> tuple[Tensor, Tensor]:
        """Expected saturating cost and its variance `(B,)` at ``x ~ N(m, S)`` (centre from :meth:`cost_centre`)."""
        am, aS = self._augment(m, S)
        ec, vc, _ = _saturating_core(am, aS, centre, self._cost_weight, True)
        return ec, vc

    def __call__(self, start_mean: Tensor, start_cov: Tensor, target_states: Tensor) -> Trajectory:
        """Predict ``H`` steps from ``x_0 ~ N(start_mean (D,), start_cov (D, D))`` for targets `(B, D)`."""
        xi = torch.as_tensor(target_states, dtype=_DT, device=self.device)
        B, D = xi.shape
        m = _as_f64(start_mean, self.device).expand(B, D)
        S = _as_f64(start_cov, self.device).expand(B, D, D)
        off = self.target_offsets
        aims = [xi] * self.horizon if off is None else [xi + off[t] for t in range(self.horizon)]
        centres = [self.cost_centre(xi)] * self.horizon if off is None else [self.cost_centre(a) for a in aims]
        pol = self.policy.moments_fn()
        step = self._step_fn()
        means, covs, ecs, vcs = [m], [S], [], []
        with _compile_settings() if self.compile else contextlib.nullcontext():
            for t in range(self.horizon):
                if t == 0:
                    m, S = step(m, S, aims[0], pol)
                else:  # the step also gives the cost of its start state x_t, reached aiming at step t - 1's aim
                    m, S, ec, vc = step(m, S, aims[t], pol, centres[t - 1])
                    ecs.append(ec)
                    vcs.append(vc)
                means.append(m)
                covs.append(S)
        ec, vc = self.cost(m, S, centres[-1])
        ecs.append(ec)
        vcs.append(vc)
        return Trajectory(
            torch.stack(means, 1), torch.stack(covs, 1), torch.stack(ecs, 1), torch.stack(vcs, 1)
        )

# Inductor's vectorised CPU code for this step's small float64 kernels wrote past its buffers (heap corruption
# with AVX2, torch 2.13, targets batches of 2-5); the step's fused loops run over a few dozen elements, so
# scalar code costs nothing measurable (docs/results/benchmarks.md). The C++ wrapper calls the step's few
# hundred small kernels and operators from compiled code rather than Python (about 5 % of a five-target J + dJ).
_INDUCTOR_OPTIONS = {"cpp.vec_isa_ok": False, "cpp_wrapper": True}


class _NoShimNotice(logging.Filter):
    """Drops inductor's compile-time notice that an operator without a C shim (the small linear algebra, the
    C++ GP rows) is called through its dispatcher: that is how the C++ wrapper calls them, at full speed."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "missing a c-shim implementation" not in str(record.msg)


@contextlib.contextmanager
def _compile_settings():
    """The settings a prediction runs the compiled step under (entered once per prediction).

    * More compiled variants (target counts, policies) than dynamo's default limit of 8 per function.
    * The forward saves no views for the backward (``recompute_views``): the backward takes the tensors
      it needs whole and slices them itself. AOTAutograd donates saved tensors to the compiled backward,
      which writes its results into their memory, and it checks that a donated tensor aliases no input or
      output, but not that it aliases another donated one. The step used to save several views of one
      buffer (the rows of the contraction's products), and with one target, where the sizes matched,
      the backward wrote gradients over each other and over products still to be read (an RBF policy's
      gradient off by a third of its norm, torch 2.13.0; ``tests/test_compile.py``). Turning donation
      off instead costs 12-18 % of a five-target evaluation.
    """
    with torch._dynamo.config.patch(recompile_limit=64), torch._functorch.config.patch(recompute_views=True):
        yield


@functools.cache
def _compiled_step():
    """``Propagator.step`` compiled, one per process and shared by every propagator (the graphs depend on the
    shapes and the layout only; dynamo's guards tell them apart), or None where ``torch.compile`` is
    unusable here (a warning is logged once)."""
    try:
        from spmt_rl.moments import _kernel

        _kernel.extension_available()  # the C++ operators and their shape functions, before tracing
        logging.getLogger("torch._inductor.ir").addFilter(_NoShimNotice())
        return _GuardedCompile(torch.compile(Propagator.step, options=_INDUCTOR_OPTIONS))
    except Exception as exc:  # noqa: BLE001 - any failure means the eager step
        _log.warning("spmt_rl: torch.compile unavailable, the propagation runs eagerly (%s: %s)",
                     type(exc).__name__, exc)
        return None


class _GuardedCompile:
    """The compiled step, and the eager one once compiling has failed (a warning, once)."""

    def __init__(self, fn):
        self.fn, self.failed = fn, False

    def __call__(self, prop, *args):
        if self.failed:
            return Propagator.step(prop, *args)
        try:
            return self.fn(prop, *args)
        except Exception as exc:  # noqa: BLE001 - if the eager step fails too, that is the error to report
            out = Propagator.step(prop, *args)
            self.failed = True
            first = (str(exc).strip().splitlines() or [""])[0]
            _log.warning("spmt_rl: compiling the propagation step failed, it runs eagerly (%s: %s)",
                         type(exc).__name__, first)
            return out
