"""Goal-conditioned cart-pole swing-up (paper section 5.1; ``docs/guide/envs.md``).

A uniform rod hangs from a cart on an infinite track. A horizontal force moves the cart; the task is
to swing the rod up and balance it with its tip at ``(tau, l)``, i.e. upright above a target cart
position ``tau``. One policy is to solve this for every ``tau`` in ``[-1.5, 1.5]`` m.

The physics (zero-order hold of the force over each 0.1 s control period, classical Runge-Kutta
with :data:`RK4_SUBSTEPS` substeps) live in plain numpy functions shared by the single and the
vectorised environment, so both give the same numbers for the same seeds and actions.
"""

from __future__ import annotations

import reprlib
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.error import DependencyNotInstalled
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from spmt_rl import _checks as check
from spmt_rl.cost import saturating
from spmt_rl.spec import GoalEnvSpec

from .registration import CARTPOLE_EPISODE_STEPS

__all__ = [
    "CartPoleParams",
    "RK4_SUBSTEPS",
    "SPMTCartPoleEnv",
    "SPMTCartPoleVectorEnv",
    "cartpole_derivatives",
    "cartpole_spec",
    "cartpole_step",
    "tip_position",
]

#: Runge-Kutta substeps per control period (0.1 s / 40 = 2.5 ms). The per-step state error against a
#: tight-tolerance reference integrator is about 1e-7 even at 30 rad/s spin and full force (tested).
RK4_SUBSTEPS = 40

STATE_NAMES = ("x", "x_dot", "theta_dot", "theta")
#: Bound of the unbounded Box dimensions (the track is infinite, the angle is not wrapped); finite so
#: that ``check_env`` does not warn, and so large that it never binds.
_UNBOUNDED = np.finfo(np.float64).max
_X, _XDOT, _THDOT, _TH = range(4)


#: field of :class:`CartPoleParams` -> (what is accepted, the test)
_PARAM_RANGES = {
    "cart_mass": ("a finite number > 0 (kg)", lambda v: v > 0),
    "pole_mass": ("a finite number > 0 (kg)", lambda v: v > 0),
    "pole_length": ("a finite number > 0 (m)", lambda v: v > 0),
    "friction": ("a finite number >= 0 (N/(m/s))", lambda v: v >= 0),
    "gravity": ("a finite number >= 0 (m/s^2)", lambda v: v >= 0),
    "max_force": ("a finite number > 0 (N)", lambda v: v > 0),
    "dt": ("a finite number > 0 (s)", lambda v: v > 0),
}


@dataclass(frozen=True)
class CartPoleParams:
    """Physical constants (paper section 5.1).

    Every field is a finite real number (``int``, ``float`` or a numpy scalar; not a ``bool``, else
    ``TypeError``), in the range given here (else ``ValueError``). Values are stored as given.

    Attributes:
        cart_mass: ``M`` in kg, > 0.
        pole_mass: ``m`` in kg (a uniform rod), > 0.
        pole_length: ``l`` in m (pivot to tip), > 0.
        friction: cart-ground friction coefficient ``b`` in N/(m/s), >= 0.
        gravity: ``g`` in m/s^2, >= 0.
        max_force: control bound in N, > 0: the force is ``max_force * action`` with the action clipped to [-1, 1].
        dt: control period in s (the force is held constant over it), > 0.
    """

    cart_mass: float = 0.5
    pole_mass: float = 0.5
    pole_length: float = 0.6
    friction: float = 0.1
    gravity: float = 9.82
    max_force: float = 10.0
    dt: float = 0.1

    def __post_init__(self) -> None:
        for f in fields(self):
            accepted, ok = _PARAM_RANGES[f.name]
            check.real(f"CartPoleParams.{f.name}", getattr(self, f.name), accepted, ok)


def cartpole_derivatives(state: np.ndarray, force: np.ndarray, p: CartPoleParams) -> np.ndarray:
    """Time derivative of the state ``(x, x_dot, theta_dot, theta)`` under a force.

    Args:
        state: `(..., 4)`; ``theta = 0`` hangs down.
        force: `(...)` horizontal force on the cart in N.
        p: physical constants.

    Returns:
        `(..., 4)` derivative ``(x_dot, x_ddot, theta_ddot, theta_dot)``.
    """
    M, m, l, b, g = p.cart_mass, p.pole_mass, p.pole_length, p.friction, p.gravity
    xdot, thdot, th = state[..., _XDOT], state[..., _THDOT], state[..., _TH]
    s, c = np.sin(th), np.cos(th)
    xddot = (2 * m * l * thdot**2 * s + 3 * m * g * s * c + 4 * force - 4 * b * xdot) / (
        4 * (M + m) - 3 * m * c**2
    )
    thddot = (-3 * m * l * thdot**2 * s * c - 6 * (M + m) * g * s - 6 * (force - b * xdot) * c) / (
        4 * l * (M + m) - 3 * m * l * c**2
    )
    return np.stack([xdot, xddot, thddot, thdot], axis=-1)


def cartpole_step(
    state: np.ndarray, force: np.ndarray, p: CartPoleParams, substeps: int = RK4_SUBSTEPS
) -> np.ndarray:
    """Advance states by one control period with the force held constant (zero-order hold).

    Args:
        state: `(..., 4)`.
        force: `(...)` in N, already within the bounds.
        p: physical constants (``p.dt`` is the period).
        substeps: classical RK4 steps per period.

    Returns:
        `(..., 4)` states one period later.
    """
    h = p.dt / substeps
    x = np.asarray(state, dtype=np.float64)
    force = np.asarray(force, dtype=np.float64)
    for _ in range(substeps):
        k1 = cartpole_derivatives(x, force, p)
        k2 = cartpole_derivatives(x + 0.5 * h * k1, force, p)
        k3 = cartpole_derivatives(x + 0.5 * h * k2, force, p)
        k4 = cartpole_derivatives(x + h * k3, force, p)
        x = x + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def tip_position(state: np.ndarray, p: CartPoleParams) -> np.ndarray:
    """Pendulum tip ``(x + l sin(theta), -l cos(theta))``: `(..., 4) -> (..., 2)`."""
    x, th = state[..., _X], state[..., _TH]
    return np.stack([x + p.pole_length * np.sin(th), -p.pole_length * np.cos(th)], axis=-1)


def cartpole_spec(p: CartPoleParams = CartPoleParams(), cost_width: float = 0.25) -> GoalEnvSpec:
    """The learner-facing description of the cart-pole.

    The cost is the saturating cost (:func:`spmt_rl.cost.saturating`) of the tip distance,
    ``1 - exp(-d^2 / (2 w^2))``. On the augmented state
    ``(x, x_dot, theta_dot, theta, sin(theta), cos(theta))`` with centre ``(tau, 0, 0, pi, 0, -1)`` it is
    the quadratic form ``d^2 = (x - tau)^2 + 2 l (x - tau) sin + l^2 sin^2 + l^2 (cos + 1)^2``.
    """
    l = p.pole_length
    W = np.zeros((6, 6))
    W[0, 0] = 1.0
    W[0, 4] = W[4, 0] = l
    W[4, 4] = l**2
    W[5, 5] = l**2
    return GoalEnvSpec(
        state_names=STATE_NAMES,
        angle_names=("theta",),
        action_names=("force",),
        action_bound=[1.0],  # actions are normalised: force = max_force * action
        target_names=("x_target",),
        target_embedding=[[1.0], [0.0], [0.0], [0.0]],
        target_offset=[0.0, 0.0, 0.0, np.pi],
        goal_to_target=[[1.0, 0.0]],
        cost_weight=W,
        cost_width=cost_width,
        dt=p.dt,
        start_mean=np.zeros(4),
        start_cov=0.1**2 * np.eye(4),
        target_low=[-1.5],
        target_high=[1.5],
    )


def _check_action(action, batch: tuple[int, ...]) -> np.ndarray:
    """Validate an action array of shape ``batch + (1,)``; return it as float64 of shape ``batch``.

    Real numbers only (``TypeError`` for bools, strings, complex numbers, objects); ``ValueError`` for a
    wrong shape or NaN/inf. Clipping to ``[-1, 1]`` is the caller's.
    """
    shape = batch + (1,)
    arr = check.real_array("action", action, f"real numbers of shape {shape}", lambda s: s == shape)
    return arr[..., 0]


def _compute_cost(achieved_goal, desired_goal, width: float) -> tuple[np.ndarray, np.ndarray]:
    """Tip distance and saturating cost, broadcasting over leading dimensions."""
    diff = np.asarray(achieved_goal, dtype=np.float64) - np.asarray(desired_goal, dtype=np.float64)
    dist2 = np.sum(diff**2, axis=-1)
    return np.sqrt(dist2), saturating(dist2, width)


class _GoalCartPoleMixin:
    """What the single and the vectorised cart-pole share: spaces, the goal API and the renderer."""

    params: CartPoleParams
    cost_width: float

    def _setup(self, params, cost_width, obs_noise_std):
        if not isinstance(params, CartPoleParams):
            raise TypeError(f"params must be a CartPoleParams, got {reprlib.repr(params)}")
        check.real("obs_noise_std", obs_noise_std, "a finite number >= 0 (the observation noise std)", lambda v: v >= 0)
        check.real("cost_width", cost_width, "a finite number > 0 (m)", lambda v: v > 0)
        self.params = params
        self.cost_width = float(cost_width)
        self.obs_noise_std = float(obs_noise_std)
        self.goal_spec = cartpole_spec(params, cost_width)
        l, big = params.pole_length, _UNBOUNDED
        self._single_observation_space = spaces.Dict(
            {
                "observation": spaces.Box(-big, big, shape=(4,), dtype=np.float64),
                "achieved_goal": spaces.Box(np.array([-big, -l]), np.array([big, l]), dtype=np.float64),
                "desired_goal": spaces.Box(np.array([-1.5, -l]), np.array([1.5, l]), dtype=np.float64),
            }
        )
        self._single_action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)

    # ----------------------------------------------------------------- goal API (batched)
    def compute_reward(self, achieved_goal, desired_goal, info=None) -> np.ndarray | float:
        """Minus the saturating tip-distance cost: `(..., 2), (..., 2) -> (...)`.

        ``info`` is ignored (accepted for Stable-Baselines3's HER, which passes a list of dicts).
        """
        _, cost = _compute_cost(achieved_goal, desired_goal, self.cost_width)
        return -cost

    def compute_terminated(self, achieved_goal, desired_goal, info=None) -> np.ndarray | bool:
        """The cart-pole never terminates (the track is infinite): all ``False``, shape `(...)`."""
        shape = np.broadcast_shapes(np.shape(achieved_goal), np.shape(desired_goal))[:-1]
        return np.zeros(shape, dtype=bool) if shape else False

    def compute_truncated(self, achieved_goal, desired_goal, info=None) -> np.ndarray | bool:
        """No goal-based truncation; the time limit comes from ``register(max_episode_steps=...)``."""
        return self.compute_terminated(achieved_goal, desired_goal, info)

    # ----------------------------------------------------------------- helpers
    def _observe(self, state, desired, rng_noise):
        obs = state + rng_noise
        return {
            "observation": obs,
            "achieved_goal": tip_position(state, self.params),
            "desired_goal": desired,
        }

    def _goal_of(self, target: np.ndarray) -> np.ndarray:
        """``desired_goal`` (tip upright over the target) for targets `(...)` -> `(..., 2)`."""
        return np.stack([target, np.full_like(target, self.params.pole_length)], axis=-1)

    def _draw_frame(self, state: np.ndarray, target: float) -> np.ndarray:
        """An RGB frame `(400, 600, 3)` uint8 of the cart, the pole and the target (OpenCV, no display)."""
        try:
            import cv2
        except ImportError as e:  # pragma: no cover - cv2 is a dependency
            raise DependencyNotInstalled("rgb_array rendering needs opencv-python-headless") from e
        W, H, half_width = 600, 400, 2.4
        scale = W / (2 * half_width)
        img = np.full((H, W, 3), 255, dtype=np.uint8)
        y0 = H // 2 + 40

        def px(x, y):
            return int(round(W / 2 + x * scale)), int(round(y0 - y * scale))

        cv2.line(img, px(-half_width, -0.05), px(half_width, -0.05), (0, 0, 0), 1)
        for x in np.arange(-2.0, 2.01, 0.5):
            cv2.line(img, px(x, -0.05), px(x, -0.09), (120, 120, 120), 1)
        # target: dashed vertical line and a marker at the goal tip position
        tx, l = float(target), self.params.pole_length
        for y in np.arange(-0.05, l, 0.06):
            cv2.line(img, px(tx, y), px(tx, min(y + 0.03, l)), (40, 160, 40), 1)
        cv2.circle(img, px(tx, l), 7, (40, 160, 40), 2, lineType=cv2.LINE_AA)
        x = float(state[_X])
        cart_w, cart_h = 0.25, 0.12
        cv2.rectangle(img, px(x - cart_w / 2, cart_h / 2), px(x + cart_w / 2, -cart_h / 2), (30, 30, 30), -1)
        tip = tip_position(np.asarray(state), self.params)
        cv2.line(img, px(x, 0.0), px(*tip), (40, 110, 200), 6, lineType=cv2.LINE_AA)
        cv2.circle(img, px(x, 0.0), 4, (200, 200, 200), -1, lineType=cv2.LINE_AA)
        return img


class SPMTCartPoleEnv(_GoalCartPoleMixin, gym.Env):
    """Goal-conditioned cart-pole swing-up and balancing at a target cart position.

    ## Observation (``Dict``)

    | key             | shape | content                                                             |
    |-----------------|-------|---------------------------------------------------------------------|
    | `observation`   | (4,)  | `(x [m], x_dot [m/s], theta_dot [rad/s], theta [rad])` + noise     |
    | `achieved_goal` | (2,)  | true pendulum tip `(x + l sin(theta), -l cos(theta))` [m]           |
    | `desired_goal`  | (2,)  | goal tip position `(tau, l)`: upright above the target `tau` [m]   |

    ``theta = 0`` hangs down, ``theta = pi`` is upright; ``theta`` is **not wrapped** (a full swing adds
    ``2 pi``), as in the original PILCO, whose learners see angles as sin/cos. ``observation`` carries
    i.i.d. Gaussian noise of std ``obs_noise_std`` (default 0.01, PILCO's cart-pole); ``achieved_goal``
    and the reward use the true state (as PILCO's ``rollout.m`` does).

    ## Action

    | index | shape | meaning                                                   | range     |
    |-------|-------|-----------------------------------------------------------|-----------|
    | 0     | (1,)  | horizontal force on the cart in units of 10 N (``max_force``) | `[-1, 1]` |

    The action is normalised (Gymnasium's recommendation): the force is ``10 * action`` N. Finite
    actions beyond ``[-1, 1]`` (beyond +-10 N) are clipped to it; NaN/inf or a shape other than ``(1,)``
    raise ``ValueError``, non-real values (bools, strings, complex numbers) ``TypeError``. Any real dtype
    (``float32`` from ``action_space.sample()``, ``float64``, integers) is accepted.

    ## Reward

    ``-(1 - exp(-d^2 / (2 * 0.25^2)))`` with ``d`` the distance of the tip from the goal tip:
    0 upright over the target, about -1 hanging down. ``info`` carries ``cost`` and ``tip_distance``.

    ## Episode

    Target: ``reset(options={"target": tau})`` with ``tau`` a real number (or a 1-element array) in
    ``[-1.5, 1.5]``; ``None`` or no ``target`` draws it uniformly from that range. ``target`` is the only
    reset option: another key raises ``ValueError``, as do a NaN or out-of-range target; a bool, a string
    or a non-dict ``options`` raise ``TypeError``. ``seed`` is ``None`` or an integer >= 0 (a numpy integer
    too). Start state ``N(0, 0.1^2 I)``. No termination; the time limit (40 steps = 4 s by default) is set
    at registration.

    ## Arguments

    ``render_mode`` (``None``, ``"human"``, ``"rgb_array"``), ``obs_noise_std`` (finite, >= 0),
    ``cost_width`` (finite, > 0, m) and ``params`` (a :class:`CartPoleParams`, which checks its own
    fields). Numbers are real numbers, not bools; a wrong type raises ``TypeError``, a value out of range
    ``ValueError``.

    The learner-facing description (named dimensions, angles, target embedding, cost) is
    :attr:`goal_spec`, a :class:`spmt_rl.spec.GoalEnvSpec`.
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 10}

    def __init__(
        self,
        render_mode: str | None = None,
        obs_noise_std: float = 0.01,
        cost_width: float = 0.25,
        params: CartPoleParams = CartPoleParams(),
    ):
        check.choice("render_mode", render_mode, self.metadata["render_modes"], allow_none=True)
        self._setup(params, cost_width, obs_noise_std)
        self.observation_space = self._single_observation_space
        self.action_space = self._single_action_space
        self.render_mode = render_mode
        self.state: np.ndarray | None = None
        self.target: float | None = None
        self._window = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        seed = check.seed(seed)
        options = check.options(options, ("target",))
        target = None if options.get("target") is None else self.goal_spec.check_target(options["target"])
        super().reset(seed=seed)
        if target is not None:
            self.target = float(target[0])
        else:
            self.target = float(self.np_random.uniform(-1.5, 1.5))
        spec = self.goal_spec
        self.state = self.np_random.multivariate_normal(spec.start_mean, spec.start_cov)
        obs = self._make_obs()
        if self.render_mode == "human":
            self.render()
        return obs, self._info(obs)

    def step(self, action):
        if self.state is None:
            raise RuntimeError("call reset() before step()")
        force = self.params.max_force * np.clip(_check_action(action, ()), -1.0, 1.0)
        self.state = cartpole_step(self.state, force, self.params)
        obs = self._make_obs()
        info = self._info(obs)
        if self.render_mode == "human":
            self.render()
        return obs, -info["cost"], False, False, info

    def _make_obs(self):
        noise = self.obs_noise_std * self.np_random.standard_normal(4) if self.obs_noise_std > 0 else 0.0
        return self._observe(self.state.copy(), self._goal_of(np.float64(self.target)), noise)

    def _info(self, obs) -> dict[str, Any]:
        dist, cost = _compute_cost(obs["achieved_goal"], obs["desired_goal"], self.cost_width)
        return {"cost": float(cost), "tip_distance": float(dist), "target": self.target, "state": self.state.copy()}

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array' to gym.make")
            return None
        if self.state is None:
            raise RuntimeError("call reset() before render()")
        frame = self._draw_frame(self.state, self.target)
        if self.render_mode == "rgb_array":
            return frame
        try:
            import pygame
        except ImportError as e:
            raise DependencyNotInstalled('human rendering needs pygame: pip install "spmt-rl[render]"') from e
        if self._window is None:
            pygame.display.init()  # display only: pygame.init() would also open audio devices
            self._window = pygame.display.set_mode(frame.shape[1::-1])
            self._clock = pygame.time.Clock()
        pygame.event.pump()
        self._window.blit(pygame.surfarray.make_surface(frame.swapaxes(0, 1)), (0, 0))
        pygame.display.flip()
        self._clock.tick(self.metadata["render_fps"])
        return None

    def close(self):
        if self._window is not None:
            import pygame

            pygame.display.quit()
            self._window = None


class SPMTCartPoleVectorEnv(_GoalCartPoleMixin, VectorEnv):
    """``num_envs`` cart-poles stepped together in numpy.

    Made by ``gym.make_vec("SPMTCartPole-v0", num_envs, vectorization_mode="vector_entry_point")``.

    Sub-environment ``i`` reproduces :class:`SPMTCartPoleEnv` reset with seed ``seed + i``: each owns a
    generator, used in the same order (target, start state, observation noise), and the physics are the
    same numpy functions, so the two agree to round-off. Truncation after ``max_episode_steps`` and
    autoreset (``NEXT_STEP`` mode) are handled here, as Gymnasium requires of vector entry points.

    ``reset(seed=...)`` takes ``None``, an integer ``s`` >= 0 (sub-environment ``i`` gets ``s + i``) or a
    sequence of ``num_envs`` such integers (sub-environment ``i`` gets ``seed[i]``).
    ``reset(options={"target": t})`` takes a scalar, a ``(1,)``, a ``(num_envs,)`` or a ``(num_envs, 1)``
    array of real targets, each in ``[-1.5, 1.5]``; targets persist over autoresets of that
    sub-environment only if given (otherwise redrawn, as in the single env). Actions have shape
    ``(num_envs, 1)``; the checks are those of :class:`SPMTCartPoleEnv`, plus ``num_envs`` and
    ``max_episode_steps`` (integers >= 1; ``None`` is the registered 40 steps).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10, "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(
        self,
        num_envs: int = 1,
        max_episode_steps: int | None = None,
        render_mode: str | None = None,
        obs_noise_std: float = 0.01,
        cost_width: float = 0.25,
        params: CartPoleParams = CartPoleParams(),
    ):
        num_envs = check.count("num_envs", num_envs, "an integer >= 1", lambda v: v >= 1)
        if max_episode_steps is not None:
            check.count("max_episode_steps", max_episode_steps, "an integer >= 1 or None", lambda v: v >= 1)
        check.choice("render_mode", render_mode, self.metadata["render_modes"], allow_none=True)
        self._setup(params, cost_width, obs_noise_std)
        self.num_envs = int(num_envs)
        if max_episode_steps is None:  # the registered time limit
            max_episode_steps = CARTPOLE_EPISODE_STEPS
        self.max_episode_steps = int(max_episode_steps)
        self.render_mode = render_mode
        self.single_observation_space = self._single_observation_space
        self.single_action_space = self._single_action_space
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.state: np.ndarray | None = None  # (num_envs, 4)
        self.target: np.ndarray | None = None  # (num_envs,)
        self._rngs: list[np.random.Generator] = []
        self._fixed_target = np.zeros(self.num_envs, dtype=bool)
        self.steps = np.zeros(self.num_envs, dtype=np.int64)
        self.prev_done = np.zeros(self.num_envs, dtype=bool)

    def reset(self, *, seed: int | list[int] | None = None, options: dict[str, Any] | None = None):
        seeds = self._check_seeds(seed)
        options = check.options(options, ("target",))
        target = options.get("target")
        t = None if target is None else self._check_targets(target)
        # self.np_random is used only to seed unseeded sub-environments
        if seeds is None:
            super().reset()
            seeds = self.np_random.integers(0, 2**63 - 1, size=self.num_envs).tolist()
        elif isinstance(seed, int | np.integer):
            super().reset(seed=seeds[0])
        else:  # one seed per sub-environment; later unseeded resets draw from all of them
            super().reset()
            self.np_random = np.random.Generator(np.random.PCG64(np.random.SeedSequence(seeds)))
        self._rngs = [seeding.np_random(s)[0] for s in seeds]
        self.target = np.zeros(self.num_envs)
        self._fixed_target[:] = target is not None
        if t is not None:
            self.target[:] = t
        self.state = np.zeros((self.num_envs, 4))
        self._reset_envs(np.ones(self.num_envs, dtype=bool))
        self.steps[:] = 0
        self.prev_done[:] = False
        obs = self._make_obs()
        return obs, self._info(obs)

    def _check_seeds(self, seed) -> list[int] | None:
        """The sub-environments' seeds of ``reset(seed=...)`` (``None`` if none were given)."""
        if seed is None:
            return None
        if isinstance(seed, int | np.integer | bool | np.bool_):
            s = check.seed(seed)
            return [s + i for i in range(self.num_envs)]
        if (
            isinstance(seed, str | bytes | Mapping)
            or not hasattr(seed, "__len__")
            or (isinstance(seed, np.ndarray) and seed.ndim != 1)
        ):
            raise TypeError(
                f"seed must be None, an integer >= 0 or a sequence of {self.num_envs} such integers, "
                f"got {reprlib.repr(seed)}"
            )
        if len(seed) != self.num_envs:
            raise ValueError(f"seed: need one seed per sub-environment ({self.num_envs}), got {len(seed)}")
        return [check.seed(s, f"seed[{i}]") for i, s in enumerate(seed)]

    def _check_targets(self, target) -> np.ndarray:
        """The ``(num_envs,)`` float64 targets of ``reset(options={"target": ...})``."""
        n = self.num_envs
        arr = check.real_array(
            "target",
            target,
            f"a number or {n} numbers (one per sub-environment): a scalar or shape (1,), ({n},) or ({n}, 1)",
            lambda s: s in ((), (1,), (n,), (n, 1)),
        )
        t = np.broadcast_to(arr.reshape(n) if arr.ndim == 2 else arr, (n,)).copy()
        if arr.size == 1:  # one target for all sub-environments
            self.goal_spec.check_target(t[0])
            return t
        for i, ti in enumerate(t):
            try:
                self.goal_spec.check_target(ti)
            except ValueError as e:
                raise ValueError(f"target[{i}] (sub-environment {i}): {e}") from None
        return t

    def _reset_envs(self, mask: np.ndarray) -> None:
        spec = self.goal_spec
        for i in np.flatnonzero(mask):
            rng = self._rngs[i]
            if not self._fixed_target[i]:
                self.target[i] = rng.uniform(-1.5, 1.5)
            self.state[i] = rng.multivariate_normal(spec.start_mean, spec.start_cov)

    def step(self, actions):
        if self.state is None:
            raise RuntimeError("call reset() before step()")
        force = self.params.max_force * np.clip(_check_action(actions, (self.num_envs,)), -1.0, 1.0)
        self.state = cartpole_step(self.state, force, self.params)
        self.steps += 1
        terminated = np.zeros(self.num_envs, dtype=bool)
        truncated = self.steps >= self.max_episode_steps
        done = self.prev_done.copy()
        if done.any():  # NEXT_STEP autoreset: this step only resets those that finished last step
            self._reset_envs(done)
            self.steps[done] = 0
            truncated[done] = False
        obs = self._make_obs()
        info = self._info(obs)
        reward = -info["cost"]
        reward[done] = 0.0
        self.prev_done = terminated | truncated
        return obs, reward, terminated, truncated, info

    def _make_obs(self):
        if self.obs_noise_std > 0:
            noise = self.obs_noise_std * np.stack([rng.standard_normal(4) for rng in self._rngs])
        else:
            noise = 0.0
        return self._observe(self.state.copy(), self._goal_of(self.target.copy()), noise)

    def _info(self, obs) -> dict[str, Any]:
        dist, cost = _compute_cost(obs["achieved_goal"], obs["desired_goal"], self.cost_width)
        return {"cost": cost, "tip_distance": dist, "target": self.target.copy(), "state": self.state.copy()}

    def render(self):
        if self.render_mode is None:
            gym.logger.warn(
                "render() called without a render_mode; pass render_mode='rgb_array' to gym.make_vec"
            )
            return None
        if self.state is None:
            raise RuntimeError("call reset() before render()")
        return tuple(self._draw_frame(s, t) for s, t in zip(self.state, self.target, strict=True))
