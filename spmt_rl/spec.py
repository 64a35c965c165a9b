"""How an environment describes itself to a learner.

A learner (the SPMT-PILCO agent, a baseline) needs to know the state layout, which state
dimensions are angles (they enter GP and policy inputs as sin/cos), the control bound, how a target
``tau`` embeds in state space and the saturating cost. :class:`GoalEnvSpec` carries exactly that,
with named dimensions, so that no learner hard-codes index lists.

Conventions
-----------
* The *augmented state* is the state followed by ``[sin, cos]`` of every angle, in the order of
  :attr:`GoalEnvSpec.angle_names` (the original PILCO's convention): for the cart-pole
  ``(x, x_dot, theta_dot, theta, sin(theta), cos(theta))``.
* The *target* ``tau`` (``T`` numbers, :attr:`target_names`) is what a user asks for; its state-space
  image is ``target_state(tau) = target_offset + target_embedding @ tau`` (a state in which the task
  is solved). Its augmented image is the cost's centre.
* The cost is the saturating cost of :mod:`spmt_rl.cost` on the augmented state:
  ``c(z) = 1 - exp(-(z - z*)^T W (z - z*) / (2 w^2))`` with ``W = cost_weight`` and ``w = cost_width``.
* The Gymnasium ``desired_goal`` observation maps to the target linearly:
  ``tau = goal_to_target @ desired_goal``.
* *Command dimensions* (:attr:`GoalEnvSpec.command_names`, optional) are state dimensions that hold
  the control applied at the last step: after a step they equal that step's action. An env whose
  commands are absolute set-points (the arm's servo pulses) can report them, so that the state
  shows where the plant sits against where it was sent. Learners take them as known: the dynamics
  model predicts only the other dimensions (:attr:`GoalEnvSpec.modelled_dims`), and a command
  dimension's next value is the action itself.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from spmt_rl._checks import real_array
from spmt_rl.cost import cost_matrix, saturating

__all__ = ["GoalEnvSpec"]


def _frozen(a, shape: tuple[int, ...], name: str) -> np.ndarray:
    arr = np.array(a, dtype=np.float64)
    if arr.shape != shape:
        raise ValueError(f"GoalEnvSpec.{name} must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"GoalEnvSpec.{name} must be finite")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class GoalEnvSpec:
    """Typed self-description of a goal-conditioned environment.

    Attributes:
        state_names: names of the ``D`` state dimensions, in the order of the ``observation`` vector.
        angle_names: the state dimensions that are angles (a subset of ``state_names``).
        action_names: names of the ``F`` control dimensions.
        action_bound: ``(F,)`` symmetric control bound ``u_max``: actions lie in ``[-u_max, u_max]``.
        target_names: names of the ``T`` target coordinates.
        target_embedding: ``(D, T)`` matrix, see :meth:`target_state`.
        target_offset: ``(D,)`` state-space offset, see :meth:`target_state`.
        goal_to_target: ``(T, G)`` matrix mapping a ``desired_goal`` observation to the target.
        cost_weight: ``(D + 2A, D + 2A)`` symmetric PSD weight ``W`` of the saturating cost on the
            augmented state (``A`` angles), before division by ``cost_width ** 2``.
        cost_width: width ``w`` of the saturating cost.
        dt: control period in seconds.
        start_mean: ``(D,)`` mean of the start-state distribution.
        start_cov: ``(D, D)`` covariance of the start-state distribution.
        target_low: ``(T,)`` lower end of the admissible target range.
        target_high: ``(T,)`` upper end of the admissible target range.
        target_rule: the env's own rule for targets within that range, or ``None`` (every target in the
            box is admissible): called by :meth:`check_target` with a finite, in-range float64 ``(T,)``
            target, it returns ``None`` if the env accepts it, else an error message naming ``target``.
            A module-level function (or a :func:`functools.partial` of one), so that the spec stays
            picklable (an env whose targets must sit on a stack of blocks checks that here).
        command_names: the state dimensions that hold the last applied control, one per action in
            ``action_names`` order, or ``()`` (none, the default); see the module docstring. They are
            not angles.
    """

    state_names: tuple[str, ...]
    angle_names: tuple[str, ...]
    action_names: tuple[str, ...]
    action_bound: np.ndarray
    target_names: tuple[str, ...]
    target_embedding: np.ndarray
    target_offset: np.ndarray
    goal_to_target: np.ndarray
    cost_weight: np.ndarray
    cost_width: float
    dt: float
    start_mean: np.ndarray
    start_cov: np.ndarray
    target_low: np.ndarray
    target_high: np.ndarray
    target_rule: Callable[[np.ndarray], str | None] | None = None
    command_names: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        for name in ("state_names", "angle_names", "action_names", "target_names", "command_names"):
            names = tuple(getattr(self, name))
            if len(set(names)) != len(names):
                raise ValueError(f"GoalEnvSpec.{name} has duplicates: {names}")
            set_(self, name, names)
        unknown = [a for a in self.angle_names if a not in self.state_names]
        if unknown:
            raise ValueError(f"GoalEnvSpec.angle_names {unknown} are not state names {self.state_names}")
        if self.command_names:
            bad = [c for c in self.command_names if c not in self.state_names or c in self.angle_names]
            if bad or len(self.command_names) != len(self.action_names):
                raise ValueError(
                    f"GoalEnvSpec.command_names {self.command_names} must name {len(self.action_names)} state "
                    f"dimensions that are not angles, one per action {self.action_names}, or be empty"
                )
        D, F, T, A = self.state_dim, self.action_dim, self.target_dim, len(self.angle_names)
        set_(self, "action_bound", _frozen(self.action_bound, (F,), "action_bound"))
        if np.any(self.action_bound <= 0):
            raise ValueError(f"GoalEnvSpec.action_bound must be positive, got {self.action_bound}")
        set_(self, "target_embedding", _frozen(self.target_embedding, (D, T), "target_embedding"))
        set_(self, "target_offset", _frozen(self.target_offset, (D,), "target_offset"))
        g2t = np.asarray(self.goal_to_target, dtype=np.float64)
        set_(
            self,
            "goal_to_target",
            _frozen(g2t, (T, g2t.shape[-1] if g2t.ndim == 2 else -1), "goal_to_target"),
        )
        W = _frozen(self.cost_weight, (D + 2 * A, D + 2 * A), "cost_weight")
        if not np.allclose(W, W.T) or np.linalg.eigvalsh(W).min() < -1e-10 * max(1.0, np.abs(W).max()):
            raise ValueError("GoalEnvSpec.cost_weight must be symmetric positive semi-definite")
        set_(self, "cost_weight", W)
        if not (self.cost_width > 0 and np.isfinite(self.cost_width)):
            raise ValueError(f"GoalEnvSpec.cost_width must be finite and positive, got {self.cost_width}")
        if not (self.dt > 0 and np.isfinite(self.dt)):
            raise ValueError(f"GoalEnvSpec.dt must be finite and positive, got {self.dt}")
        set_(self, "start_mean", _frozen(self.start_mean, (D,), "start_mean"))
        set_(self, "start_cov", _frozen(self.start_cov, (D, D), "start_cov"))
        set_(self, "target_low", _frozen(self.target_low, (T,), "target_low"))
        set_(self, "target_high", _frozen(self.target_high, (T,), "target_high"))
        if np.any(self.target_low > self.target_high):
            raise ValueError("GoalEnvSpec.target_low must not exceed target_high")
        if self.target_rule is not None and not callable(self.target_rule):
            raise TypeError(f"GoalEnvSpec.target_rule must be callable or None, got {self.target_rule!r}")

    # ----------------------------------------------------------------- sizes and indices
    @property
    def state_dim(self) -> int:
        """``D``, the number of state dimensions."""
        return len(self.state_names)

    @property
    def action_dim(self) -> int:
        """``F``, the number of control dimensions."""
        return len(self.action_names)

    @property
    def target_dim(self) -> int:
        """``T``, the number of target coordinates."""
        return len(self.target_names)

    @property
    def goal_dim(self) -> int:
        """``G``, the size of the ``desired_goal`` observation."""
        return self.goal_to_target.shape[1]

    @property
    def angle_dims(self) -> tuple[int, ...]:
        """Indices of the angle dimensions in the state vector."""
        return tuple(self.state_names.index(a) for a in self.angle_names)

    @property
    def non_angle_dims(self) -> tuple[int, ...]:
        """Indices of the state dimensions that are not angles, in state order."""
        return tuple(i for i, n in enumerate(self.state_names) if n not in self.angle_names)

    @property
    def command_dims(self) -> tuple[int, ...]:
        """Indices of the command dimensions in the state vector, in action order (empty: none)."""
        return tuple(self.state_names.index(c) for c in self.command_names)

    @property
    def modelled_dims(self) -> tuple[int, ...]:
        """Indices of the state dimensions a dynamics model predicts: all but the command dimensions."""
        return tuple(i for i in range(self.state_dim) if i not in self.command_dims)

    @property
    def augmented_names(self) -> tuple[str, ...]:
        """Names of the augmented state: the state, then ``sin(a), cos(a)`` for every angle ``a``."""
        trig = tuple(f"{f}({a})" for a in self.angle_names for f in ("sin", "cos"))
        return self.state_names + trig

    def index(self, name: str) -> int:
        """Index of a named dimension of the augmented state (which starts with the state)."""
        try:
            return self.augmented_names.index(name)
        except ValueError:
            raise ValueError(f"unknown dimension {name!r}; known: {self.augmented_names}") from None

    # ----------------------------------------------------------------- maps (numpy, batched)
    def augment(self, state: np.ndarray) -> np.ndarray:
        """Append ``[sin, cos]`` of each angle: ``(..., D) -> (..., D + 2A)``."""
        state = np.asarray(state, dtype=np.float64)
        ang = state[..., list(self.angle_dims)]
        trig = np.stack([np.sin(ang), np.cos(ang)], axis=-1).reshape(*ang.shape[:-1], -1)
        return np.concatenate([state, trig], axis=-1)

    def target_state(self, target: np.ndarray) -> np.ndarray:
        """State-space image of targets: ``(..., T) -> (..., D)``."""
        target = np.asarray(target, dtype=np.float64)
        if target.shape[-1:] != (self.target_dim,):
            raise ValueError(f"target must end in ({self.target_dim},), got shape {target.shape}")
        return self.target_offset + target @ self.target_embedding.T

    def target_from_goal(self, desired_goal: np.ndarray) -> np.ndarray:
        """Target from a ``desired_goal`` observation: ``(..., G) -> (..., T)``."""
        desired_goal = np.asarray(desired_goal, dtype=np.float64)
        return desired_goal @ self.goal_to_target.T

    @property
    def cost_matrix(self) -> np.ndarray:
        """``W / w^2`` `(D + 2A, D + 2A)`, the cost's exponent's weight (:func:`spmt_rl.cost.cost_matrix`)."""
        return cost_matrix(self.cost_weight, self.cost_width)

    def _quad(self, state: np.ndarray, target: np.ndarray) -> np.ndarray:
        diff = self.augment(state) - self.augment(self.target_state(target))
        return np.einsum("...i,ij,...j->...", diff, self.cost_weight, diff)

    def cost(self, state: np.ndarray, target: np.ndarray) -> np.ndarray:
        """Saturating cost (:func:`spmt_rl.cost.saturating`) of states for targets (numpy, broadcasting):
        ``(..., D), (..., T) -> (...)``."""
        return saturating(self._quad(state, target), self.cost_width)

    def distance(self, state: np.ndarray, target: np.ndarray) -> np.ndarray:
        """The distance the cost saturates, ``sqrt((z - z*)^T W (z - z*))`` on the augmented state (a tip's
        distance from its goal, for a cost that weighs the tip's coordinates by one):
        ``(..., D), (..., T) -> (...)``."""
        return np.sqrt(np.maximum(self._quad(state, target), 0.0))

    def check_target(self, target) -> np.ndarray:
        """Validate a target; return it as a float64 ``(T,)`` array.

        A target is ``T`` real numbers (a scalar where ``T = 1``): booleans, strings, complex numbers and
        other objects raise ``TypeError``. It must have ``T`` elements, be finite, lie in
        ``[target_low, target_high]`` and, where the env sets one, pass its :attr:`target_rule`; else
        ``ValueError``.
        """
        T = self.target_dim
        accepted = f"{T} real number{'s' if T > 1 else ''} {list(self.target_names)}"
        arr = np.atleast_1d(real_array("target", target, accepted, lambda s: s == (T,) or (T == 1 and s == ())))
        if np.any(arr < self.target_low) or np.any(arr > self.target_high):
            raise ValueError(
                f"target {arr.tolist()} outside the admissible range "
                f"[{self.target_low.tolist()}, {self.target_high.tolist()}]"
            )
        if self.target_rule is not None:
            error = self.target_rule(arr.copy())
            if error is not None:
                raise ValueError(error)
        return arr

    def target_grid(self, per_coordinate: int) -> np.ndarray:
        """`(m, T)` the admissible points (:meth:`check_target`) of a grid of ``per_coordinate`` evenly spaced values
        per target coordinate over ``[target_low, target_high]``, in grid order."""
        axes = [np.linspace(lo, hi, per_coordinate) for lo, hi in zip(self.target_low, self.target_high, strict=True)]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, self.target_dim)
        keep = []
        for g in grid:
            try:
                self.check_target(g)
            except ValueError:
                continue
            keep.append(g)
        return np.array(keep, dtype=np.float64).reshape(-1, self.target_dim)

    def sample_targets(self, n: int, rng: np.random.Generator, grid: int = 9) -> np.ndarray:
        """`(n, T)` admissible targets (:meth:`check_target`), drawn with ``rng``: uniformly over the target
        range, or, where the env's rule admits almost none of those (targets on a lattice, say), from
        :meth:`target_grid` with ``grid`` points per coordinate (without repeats while it has enough points).

        Raises:
            ValueError: neither way finds ``n`` admissible targets.
        """
        out = []
        for _ in range(50 * n):
            if len(out) == n:
                break
            try:
                out.append(self.check_target(rng.uniform(self.target_low, self.target_high)))
            except ValueError:
                continue
        if len(out) < n:
            ok = self.target_grid(grid)
            if not len(ok):
                raise ValueError(f"no admissible target found in [{self.target_low.tolist()}, "
                                 f"{self.target_high.tolist()}] (check target_low, target_high and target_rule)")
            picks = rng.choice(len(ok), size=n - len(out), replace=n - len(out) > len(ok))
            out += [ok[i] for i in picks]
        return np.array(out, dtype=np.float64).reshape(n, self.target_dim)

    def check_target_cov(self, target_cov) -> np.ndarray:
        """Validate a target covariance ``Xi`` in state space; return it as an exactly symmetric float64 `(D, D)`.

        ``None`` means deterministic targets (zeros). ``Xi`` must be finite, symmetric (to round-off) and
        positive semi-definite.
        """
        D = self.state_dim
        if target_cov is None:
            return np.zeros((D, D))
        try:
            xi = np.asarray(target_cov, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"target_cov must be a ({D}, {D}) matrix of numbers, got {target_cov!r}") from None
        if xi.shape != (D, D):
            raise ValueError(f"target_cov must be a ({D}, {D}) matrix in state space {self.state_names}, "
                             f"got shape {xi.shape}")
        if not np.all(np.isfinite(xi)):
            raise ValueError("target_cov must be finite")
        if not np.allclose(xi, xi.T) or np.linalg.eigvalsh(0.5 * (xi + xi.T)).min() < -1e-12:
            raise ValueError("target_cov must be a symmetric positive semi-definite matrix")
        return 0.5 * (xi + xi.T)
