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

import contextlib
import hashlib
import io
import logging
import os
import shutil
import socket
import warnings
import zipfile
from collections.abc import Iterator
from dataclasses import asdict, fields
from pathlib import Path
from typing import Any

try:
    import fcntl
except ImportError:  # not POSIX (Windows): run directories are not locked
    fcntl = None

import numpy as np
import torch

from spmt_rl import __version__

__all__ = ["CHECKPOINT_FORMAT", "LOCK_NAME", "RunDirectoryInUse", "agent_state", "hold_run_dir",
           "previous_checkpoint", "read_checkpoint", "read_state", "restore_agent", "save_checkpoint", "write_state"]

log = logging.getLogger(__name__)

#: The layout version written: 2 seals the state with a SHA-256 digest. Format 1 (plain, no digest) is
#: still read, checked by the zip archive's CRCs.
CHECKPOINT_FORMAT = 2
_READABLE = (1, 2)
_KEYS = {"config", "spec_state_names", "rollouts", "model", "policy", "torch_rng", "numpy_rng", "history"}


#: The file in a run directory that the process learning there holds locked (see :func:`hold_run_dir`).
LOCK_NAME = "learn.lock"


class RunDirectoryInUse(RuntimeError):
    """Another process is learning in the run directory: two would overwrite each other's checkpoints."""


@contextlib.contextmanager
def hold_run_dir(log_dir: str | os.PathLike | None) -> Iterator[None]:
    """Hold ``log_dir`` for this process while the block runs (``None``: nothing to hold).

    An exclusive, non-blocking ``flock`` on ``log_dir / LOCK_NAME``, which records who holds it. The
    operating system releases it when the holder exits, however it ends, so a killed run leaves no
    stale lock; the file itself stays. Where ``fcntl`` is missing (not POSIX) nothing is locked; where the
    file system refuses locks (some network mounts) a ``RuntimeWarning`` says so and nothing is locked.

    Raises:
        RunDirectoryInUse: another process (or another open of the same directory in this one) holds it.
    """
    if log_dir is None or fcntl is None:
        yield
        return
    log_dir = Path(log_dir)
    log_dir.mkdir(parents=True, exist_ok=True)
    with open(log_dir / LOCK_NAME, "a+", encoding="utf-8") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            holder = f.read().strip() or "another process"
            raise RunDirectoryInUse(
                f"run directory {str(log_dir)!r} is in use by {holder}: two learners there would overwrite "
                "each other's checkpoints; wait for it to finish or stop it (it resumes from its checkpoint), "
                "or give this one another log_dir") from None
        except OSError as e:  # a file system without locks (some network mounts): learn, but say so
            warnings.warn(f"could not lock run directory {str(log_dir)!r} ({e}); a second learner there would "
                          "not be stopped", RuntimeWarning, stacklevel=3)
            locked = False
        else:
            locked = True
            f.seek(0)
            f.truncate()
            f.write(f"pid {os.getpid()} on {socket.gethostname()}\n")
            f.flush()
        try:
            yield
        finally:
            if locked:
                f.seek(0)
                f.truncate()  # nobody named; the lock itself goes with the file's close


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
        "beam": [{k: v.detach().clone() for k, v in p.state_dict().items()} for p in agent.beam],
        "torch_rng": agent.generator.get_state(),
        "device": agent.device.type,
        "numpy_rng": _np_rng_state(agent.np_rng),
        "history": [_plain(h) for h in agent.history],
    }


def previous_checkpoint(path: str | os.PathLike) -> Path:
    """Where :func:`save_checkpoint` keeps the checkpoint that ``path`` replaced: ``<stem>.prev<suffix>``."""
    path = Path(path)
    return path.with_name(f"{path.stem}.prev{path.suffix}")


def save_checkpoint(agent, path: str | os.PathLike) -> None:
    """Write :func:`agent_state` to ``path``, sealed with its SHA-256 digest, atomically.

    The new file is written beside ``path``, read back and verified, and only then renamed over
    ``path``. The checkpoint it replaces, if it verifies, is kept as :func:`previous_checkpoint`,
    so a damaged file never costs more than the last trial.

    Raises:
        ValueError: ``path`` is a directory.
    """
    write_state(agent_state(agent), path)


def write_state(state: dict[str, Any], path: str | os.PathLike) -> None:
    """Seal a checkpoint dictionary and write it to ``path`` as :func:`save_checkpoint` does."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"checkpoint path {path} is a directory; name a file, e.g. {path / 'agent.pt'}")
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    torch.save(state, buf)
    payload = buf.getvalue()
    sealed = {"format": CHECKPOINT_FORMAT, "sha256": hashlib.sha256(payload).hexdigest(),
              "payload": torch.frombuffer(bytearray(payload), dtype=torch.uint8)}  # fmt: skip
    tmp, prev_tmp = path.with_name(path.name + ".tmp"), path.with_name(path.name + ".prev.tmp")
    try:
        torch.save(sealed, tmp)
        read_state(tmp)
        if path.exists():
            try:
                read_state(path)
            except ValueError as e:
                log.warning("not keeping %s as the previous checkpoint: %s", path, e)
            else:
                shutil.copyfile(path, prev_tmp)
                os.replace(prev_tmp, previous_checkpoint(path))
        os.replace(tmp, path)
    finally:  # a write that failed (a full disk, say) leaves neither half-written file behind
        tmp.unlink(missing_ok=True)
        prev_tmp.unlink(missing_ok=True)


def read_state(path: str | os.PathLike) -> dict[str, Any]:
    """The state dictionary of a checkpoint file whose archive CRCs and (format 2) digest check out.

    Raises:
        ValueError: the file is unreadable, truncated or corrupt, or not a checkpoint of a readable format.
    """
    path = Path(path)
    try:
        with zipfile.ZipFile(path) as z:
            bad = z.testzip()
    except (OSError, zipfile.BadZipFile) as e:
        raise ValueError(f"cannot read checkpoint {path}: {e}") from None
    if bad is not None:
        raise ValueError(f"checkpoint {path} is corrupt: its record {bad!r} fails its CRC check")
    try:
        outer = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - torch raises many types for corrupt files
        raise ValueError(f"cannot read checkpoint {path}: {e}") from e
    fmt = outer.get("format") if isinstance(outer, dict) else None
    if fmt not in _READABLE:
        found = fmt if isinstance(outer, dict) else type(outer).__name__
        raise ValueError(f"{path} is not an spmt-rl checkpoint of format {' or '.join(map(str, _READABLE))} "
                         f"(found {found})")  # fmt: skip
    if fmt == 1:
        return outer
    payload = outer.get("payload")
    sealed = isinstance(payload, torch.Tensor) and payload.dtype == torch.uint8 and isinstance(outer.get("sha256"), str)
    if not sealed:
        raise ValueError(f"checkpoint {path} is corrupt: no sealed payload")
    data = payload.numpy().tobytes()
    if hashlib.sha256(data).hexdigest() != outer["sha256"]:
        raise ValueError(f"checkpoint {path} is corrupt: its contents do not match their SHA-256 digest")
    try:
        return torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001
        raise ValueError(f"cannot read checkpoint {path}: {e}") from e


def _version(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(p) for p in str(text).split("+")[0].split(".")[:3])
    except ValueError:
        raise ValueError(f"unreadable package version {text!r}") from None


def read_checkpoint(path: str | os.PathLike, config_type) -> dict[str, Any]:
    """Read and verify a checkpoint; its ``config`` becomes a ``config_type`` instance.

    Raises:
        ValueError: the file is unreadable, truncated or corrupt (CRC or digest), not a checkpoint of a
            readable format, written by a newer spmt-rl, incomplete, or its configuration has fields
            that ``config_type`` does not know.
    """
    state = read_state(Path(path))
    missing = _KEYS - set(state)
    if missing:
        raise ValueError(f"checkpoint {path} lacks {sorted(missing)}")
    written = state.get("package_version", "0")
    if _version(written) > _version(__version__):
        raise ValueError(f"checkpoint {path} was written by spmt-rl {written}, newer than this {__version__}; "
                         "upgrade spmt-rl to read it")  # fmt: skip
    if not isinstance(state["config"], dict):
        raise ValueError(f"checkpoint {path} has no configuration dictionary")
    known = {f.name for f in fields(config_type)}
    unknown = set(state["config"]) - known
    if unknown:
        raise ValueError(f"checkpoint {path} has configuration fields this version does not know: {sorted(unknown)}")
    state["config"] = config_type(**state["config"])
    return state


def restore_agent(agent, state: dict[str, Any]) -> None:
    """Put a checkpoint's data, model, policy, generators and history into a freshly built ``agent``.

    Raises:
        ValueError: the checkpoint is for another env, or holds rollouts, model or policy tensors of the
            wrong shape or with NaN/inf, or generator states that do not load.
    """

    spec = agent.spec
    if list(spec.state_names) != list(state["spec_state_names"]):
        raise ValueError(f"checkpoint is for states {state['spec_state_names']}, env has {spec.state_names}")
    agent.rollouts = [_checked_rollout(i, r, spec) for i, r in enumerate(_as_list(state["rollouts"], "rollouts"))]
    if state["model"] is not None:
        _check_finite("model", state["model"])
        try:
            agent.model.load_state_dict(state["model"])
        except (KeyError, RuntimeError, TypeError) as e:
            raise ValueError(f"the checkpoint's GP model does not load: {e}") from None
    _load_policy(agent.policy, state["policy"], "policy")
    beam = _as_list(state.get("beam", []), "beam")  # format 2 checkpoints before the beam have none
    if len(beam) > len(agent.beam):
        raise ValueError(f"the checkpoint holds {len(beam)} beam policies, the configuration at most {len(agent.beam)}")
    agent.beam = agent.beam[: len(beam)]
    for i, (member, pol) in enumerate(zip(agent.beam, beam, strict=True)):
        _load_policy(member, pol, f"beam policy {i}")
    saved = state.get("device", "cpu")
    if saved != agent.device.type:
        raise ValueError(f"the checkpoint's random generator is a {saved} one, the agent's a {agent.device.type} one: "
                         f"resume on the same kind of device (device={saved!r})")
    try:
        agent.generator.set_state(state["torch_rng"])
        agent.np_rng.bit_generator.state = _np_rng_from_state(state["numpy_rng"])
    except (RuntimeError, TypeError, ValueError, KeyError) as e:
        raise ValueError(f"the checkpoint's random generator states do not load: {e}") from None
    agent.history = [h for h in _as_list(state["history"], "history") if isinstance(h, dict)]
    if len(agent.history) != len(state["history"]):
        raise ValueError("the checkpoint's history holds entries that are not records")


def _load_policy(policy, pol, name: str) -> None:
    """Load a checkpoint's policy tensors ``pol`` into ``policy``, checked (shapes, NaN/inf)."""
    if not isinstance(pol, dict):
        raise ValueError(f"the checkpoint's {name} is not a dictionary of tensors")
    _check_finite(name, pol)
    policy.fit_state(pol, name)  # e.g. the RBF policy's number of centres comes from the checkpoint
    expected = {k: tuple(v.shape) for k, v in policy.state_dict().items()}
    got = {k: tuple(v.shape) for k, v in pol.items() if isinstance(v, torch.Tensor)}
    if got != expected:
        raise ValueError(f"the checkpoint's {name} tensors {got} do not fit this policy {expected}")
    policy.load_state_dict(pol)


def _as_list(x, name: str) -> list:
    if not isinstance(x, list):
        raise ValueError(f"the checkpoint's {name} is not a list")
    return x


def _check_finite(name: str, tree) -> None:
    """NaN anywhere in the tensors of a (nested) dictionary, or inf outside a constraint's bounds (an
    unbounded constraint is stored as inf), is a ``ValueError`` naming the entry."""
    if isinstance(tree, dict):
        for k, v in tree.items():
            _check_finite(f"{name}.{k}", v)
    elif isinstance(tree, torch.Tensor) and tree.is_floating_point():
        bad = torch.isnan(tree) if "constraint" in name else ~torch.isfinite(tree)
        if bool(bad.any()):
            raise ValueError(f"the checkpoint's {name} holds NaN or inf")


def _checked_rollout(i: int, r, spec) -> dict[str, np.ndarray]:
    """A checkpoint's rollout ``i`` as NumPy arrays, checked against the env's sizes."""
    if not isinstance(r, dict) or set(r) != {"states", "actions", "next_states", "costs", "target"}:
        raise ValueError(f"the checkpoint's rollout {i} is not a rollout record")
    out = {k: v.numpy() for k, v in r.items()}
    H = len(out["states"])
    D, F, T = spec.state_dim, spec.action_dim, spec.target_dim
    shapes = {"states": (H, D), "actions": (H, F), "next_states": (H, D), "costs": (H,), "target": (T,)}
    for k, shape in shapes.items():
        if out[k].shape != shape:
            raise ValueError(f"the checkpoint's rollout {i} has {k} of shape {out[k].shape}, expected {shape}")
        if k != "costs" and not np.all(np.isfinite(out[k])):
            raise ValueError(f"the checkpoint's rollout {i} has NaN or inf in its {k}")
    return out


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
