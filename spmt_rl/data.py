"""Transition datasets for the dynamics model, laid out by an environment's :class:`GoalEnvSpec`.

The GP input is the state with every angle replaced by its ``[sin, cos]`` pair, followed by the
control: ``(non-angle state dims in state order, sin a1, cos a1, ..., u1, ...)``; for the cart-pole
``(x, x_dot, theta_dot, sin(theta), cos(theta), force)``. The targets are the state differences
``x_{t+1} - x_t`` of the ``E`` state dimensions a model predicts (:attr:`GoalEnvSpec.modelled_dims`: all
``D`` but the command dimensions, whose next value is the action; angles unwrapped, as the environments
report them).
"""

from __future__ import annotations

import numpy as np
import torch

from spmt_rl.spec import GoalEnvSpec

__all__ = ["gp_input_names", "gp_inputs", "transition_dataset"]


def gp_input_names(spec: GoalEnvSpec) -> tuple[str, ...]:
    """Names of the GP input dimensions."""
    plain = tuple(spec.state_names[i] for i in spec.non_angle_dims)
    trig = tuple(f"{f}({a})" for a in spec.angle_names for f in ("sin", "cos"))
    return plain + trig + spec.action_names


def gp_inputs(states, actions, spec: GoalEnvSpec) -> torch.Tensor:
    """GP inputs from states `(N, D)` and actions `(N, F)` -> `(N, D + A + F)` float64."""
    states = np.asarray(states, dtype=np.float64)
    actions = np.asarray(actions, dtype=np.float64)
    if states.ndim != 2 or states.shape[1] != spec.state_dim:
        raise ValueError(f"states must be (N, {spec.state_dim}), got {states.shape}")
    if actions.shape != (states.shape[0], spec.action_dim):
        raise ValueError(f"actions must be ({states.shape[0]}, {spec.action_dim}), got {actions.shape}")
    aug = spec.augment(states)
    plain = aug[:, list(spec.non_angle_dims)]
    trig = aug[:, spec.state_dim :]
    return torch.from_numpy(np.concatenate([plain, trig, actions], axis=1))


def transition_dataset(states, actions, next_states, spec: GoalEnvSpec) -> tuple[torch.Tensor, torch.Tensor]:
    """``(X, Y)``: GP inputs `(N, D + A + F)` and state differences `(N, E)` of the modelled dims, float64."""
    next_states = np.asarray(next_states, dtype=np.float64)
    X = gp_inputs(states, actions, spec)
    if next_states.shape != (X.shape[0], spec.state_dim):
        raise ValueError(f"next_states must be ({X.shape[0]}, {spec.state_dim}), got {next_states.shape}")
    if spec.command_dims:
        sent = next_states[:, list(spec.command_dims)]
        actions = np.asarray(actions, dtype=np.float64)
        if not np.allclose(sent, actions, rtol=0, atol=1e-6):
            worst = int(np.abs(sent - actions).max(1).argmax())
            raise ValueError(
                f"next_states' command dims {spec.command_names} must equal the actions taken; transition {worst} "
                f"has {sent[worst].tolist()} after the action {actions[worst].tolist()}"
            )
    diff = next_states - np.asarray(states, dtype=np.float64)
    return X, torch.from_numpy(np.ascontiguousarray(diff[:, list(spec.modelled_dims)]))
