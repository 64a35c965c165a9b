"""Checkpoints of an SPMT-PILCO agent: everything needed to resume learning bit for bit.

A checkpoint is a ``torch.save`` file of plain tensors, numbers, strings and lists (no pickled
objects), written atomically: a temporary file, then a rename, so an interruption leaves either the
old checkpoint or the new one. It is read with ``torch.load(weights_only=True)``, so loading one
cannot execute code. Tensors load to the CPU first (``map_location``) and move to the agent's device.

Contents: the format number, the package version, the agent's configuration, the env's state
names, the device type the agent ran on, every rollout, the GP (data, hyperparameters, inducing
inputs), the policy's parameters, the states of the agent's two random generators, and the
per-trial history.
"""

from __future__ import annotations

import os
from dataclasses import asdict, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch

from spmt_rl import __version__

__all__ = ["CHECKPOINT_FORMAT", "agent_state", "read_checkpoint", "restore_agent", "save_checkpoint"]

#: The layout version; :func:`read_checkpoint` refuses any other.
CHECKPOINT_FORMAT = 1


def agent_state(agent) -> dict[str, Any]:
    """The checkpoint dictionary of an agent (see the module docstring)."""
    return {
        "format": CHECKPOINT_FORMAT,
        "package_version": __version__,
        "config": asdict(agent.config),
        "spec_state_names": list(agent.spec.state_names),
        "rollouts": [{k: torch.as_tensor(v) for k, v in r.items()} for r in agent.rollouts],
        "model": agent.model.state_dict() if agent.model.num_data else None,
        "policy": {k: v.detach().clone() for k, v in agent.policy.state_dict().items()},
        "torch_rng": agent.generator.get_state(),
        "device": agent.device.type,
        "numpy_rng": _np_rng_state(agent.np_rng),
        "history": [_plain(h) for h in agent.history],
    }


def save_checkpoint(agent, path: str | os.PathLike) -> None:
    """Write :func:`agent_state` to ``path`` atomically (temporary file, then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(agent_state(agent), tmp)
    os.replace(tmp, path)


def read_checkpoint(path: str | os.PathLike, config_type) -> dict[str, Any]:
    """Read and check a checkpoint; its ``config`` becomes a ``config_type`` instance.

    Raises:
        ValueError: the file is unreadable or corrupt, not a checkpoint of :data:`CHECKPOINT_FORMAT`,
            or its configuration has fields that ``config_type`` does not know.
    """
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - torch raises many types for corrupt files
        raise ValueError(f"cannot read checkpoint {path}: {e}") from e
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        found = state.get("format") if isinstance(state, dict) else type(state).__name__
        raise ValueError(f"{path} is not an spmt-rl checkpoint of format {CHECKPOINT_FORMAT} (found {found})")
    missing = {"config", "spec_state_names", "rollouts", "model", "policy", "torch_rng", "numpy_rng",
               "history"} - set(state)  # fmt: skip
    if missing:
        raise ValueError(f"checkpoint {path} lacks {sorted(missing)}")
    known = {f.name for f in fields(config_type)}
    unknown = set(state["config"]) - known
    if unknown:
        raise ValueError(f"checkpoint {path} has configuration fields this version does not know: {sorted(unknown)}")
    state["config"] = config_type(**state["config"])
    return state


def restore_agent(agent, state: dict[str, Any]) -> None:
    """Put a checkpoint's data, model, policy, generators and history into a freshly built ``agent``."""
    from .policies import RBFPolicy

    if list(agent.spec.state_names) != list(state["spec_state_names"]):
        raise ValueError(f"checkpoint is for states {state['spec_state_names']}, env has {agent.spec.state_names}")
    agent.rollouts = [{k: v.numpy() for k, v in r.items()} for r in state["rollouts"]]
    if state["model"] is not None:
        agent.model.load_state_dict(state["model"])
    if isinstance(agent.policy, RBFPolicy):  # the number of centres comes from the checkpoint
        agent.policy.centres.data = torch.zeros_like(state["policy"]["centres"], device=agent.device)
        agent.policy.targets.data = torch.zeros_like(state["policy"]["targets"], device=agent.device)
    agent.policy.load_state_dict(state["policy"])
    saved = state.get("device", "cpu")
    if saved != agent.device.type:
        raise ValueError(f"the checkpoint's random generator is a {saved} one, the agent's a {agent.device.type} one: "
                         f"resume on the same kind of device (device={saved!r})")
    agent.generator.set_state(state["torch_rng"])
    agent.np_rng.bit_generator.state = _np_rng_from_state(state["numpy_rng"])
    agent.history = list(state["history"])


def _np_rng_state(rng: np.random.Generator) -> dict:
    st = rng.bit_generator.state
    return {
        "bit_generator": st["bit_generator"],
        "state": str(st["state"]["state"]),
        "inc": str(st["state"]["inc"]),
        "has_uint32": int(st["has_uint32"]),
        "uinteger": int(st["uinteger"]),
    }


def _np_rng_from_state(d: dict) -> dict:
    return {
        "bit_generator": d["bit_generator"],
        "state": {"state": int(d["state"]), "inc": int(d["inc"])},
        "has_uint32": d["has_uint32"],
        "uinteger": d["uinteger"],
    }


def _plain(x):
    """Recursively convert numpy scalars/arrays to plain Python (for weights_only checkpoints)."""
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_plain(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    return x
