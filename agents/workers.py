"""The policy-search objective split over processes: the training targets shared out, one core each.

``E_tau[J(theta)]`` is a mean over the training targets, and the targets' predictions are independent.
With ``search_workers = W > 1`` the ``B`` targets are cut into ``min(W, B)`` contiguous chunks
(sizes differing by at most one, the larger first). The agent's process predicts the first chunk; each
of ``W - 1`` worker processes, started once per :meth:`SPMTPILCO.learn <spmt_rl.agents.SPMTPILCO.learn>`,
predicts one other chunk. Per evaluation the parameters go out, every process computes its chunk's summed
expected cost and its gradient, and the agent adds the parts in chunk order:

    J = (J_0 + J_1 + ... ) / B,     dJ = (dJ_0 + dJ_1 + ...) / B.

The sum is in a fixed order and every process runs the same code with the same thread count, so a run
is reproducible: the same seed and settings give the same result, bit for bit. It is not bitwise the
run with another worker count (the targets' costs are added in another grouping, about ``1e-16``
relative), which is why ``search_workers`` is part of the agent's configuration and checkpoint.

A worker gets, at the start of each policy search, the propagator's constants (the spec, a copy of
the policy, the GP factors, ``Xi``, the horizon, the start state and its targets), then only parameter
vectors. An exception in a worker (for example a failed factorisation at a line-search point far
outside the sensible range) is raised again in the agent's process with its own type, so the search
handles it as it would in one process. A worker that dies raises ``RuntimeError``.
"""

from __future__ import annotations

import os
import pickle
import secrets
import subprocess
import sys
import tempfile
import traceback
from collections.abc import Callable, Sequence
from multiprocessing.connection import Client, Listener

import numpy as np
import torch
from torch import Tensor

from .propagation import Propagator

__all__ = ["ObjectiveWorkers", "chunks"]


def chunks(n_targets: int, workers: int) -> list[slice]:
    """Contiguous slices of ``range(n_targets)`` for ``min(workers, n_targets)`` processes, the larger first."""
    k = max(1, min(int(workers), int(n_targets)))
    sizes = [n_targets // k + (1 if i < n_targets % k else 0) for i in range(k)]
    edges = np.cumsum([0] + sizes)
    return [slice(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:], strict=True)]


def _chunk_cost(prop: Propagator, start_mean, start_cov, targets: Tensor, params: list[Tensor]
                ) -> tuple[Tensor, list[Tensor]]:
    """The expected cost summed over the horizon and over ``targets`` `(b, D)`, and its gradient with
    respect to ``params`` (zeros for a parameter it does not reach)."""
    with torch.enable_grad():
        loss = prop(start_mean, start_cov, targets).cost_means.sum()
        grads = torch.autograd.grad(loss, params, allow_unused=True)
    return loss.detach(), [torch.zeros_like(p) if g is None else g for p, g in zip(params, grads, strict=True)]


def _put(conn, msg) -> None:
    """Send with the standard pickler: torch registers fd-sharing reductions on multiprocessing's,
    which need the parent's multiprocessing auth key; plain pickling copies the (small) tensors."""
    conn.send_bytes(pickle.dumps(msg, protocol=pickle.HIGHEST_PROTOCOL))


def _get(conn):
    return pickle.loads(conn.recv_bytes())


def _main() -> None:
    """Entry point of a worker process: ``address threads`` as arguments, the auth key on stdin."""
    address, threads = sys.argv[1], int(sys.argv[2])
    key = bytes.fromhex(sys.stdin.readline().strip())
    with Client(address, authkey=key) as conn:
        _serve(conn, threads)


def _serve(conn, threads: int) -> None:
    """A worker's loop: ``("setup", state)``, ``("eval", values)``, ``("close",)``."""
    torch.set_num_threads(threads)
    prop = params = state = None
    while True:
        try:
            msg = _get(conn)
        except EOFError:
            return
        if msg[0] == "close":
            return
        try:
            if msg[0] == "setup":
                state = msg[1]
                prop = Propagator(state["spec"], state["policy"], state["factors"], state["target_cov"],
                                  state["horizon"], compile=state["compile"], target_offsets=state["target_offsets"])
                params = [p for p in state["policy"].parameters() if p.requires_grad]
                _put(conn, ("ok",))
            else:
                with torch.no_grad():
                    for p, v in zip(params, msg[1], strict=True):
                        p.copy_(v)
                loss, grads = _chunk_cost(prop, state["start_mean"], state["start_cov"], state["targets"], params)
                _put(conn, ("ok", loss, grads))
        except Exception as e:  # noqa: BLE001 - every failure goes back to the agent's process
            try:
                _put(conn, ("error", e, traceback.format_exc()))
            except Exception:  # noqa: BLE001 - an exception that cannot be pickled
                _put(conn, ("error", RuntimeError(f"{type(e).__name__}: {e}"), traceback.format_exc()))


class _SplitCost(torch.autograd.Function):
    """``(local + sum of the workers' parts) / B`` with the summed gradient, as one differentiable scalar."""

    @staticmethod
    def forward(ctx, run: Callable[[], tuple[Tensor, list[Tensor]]], *params: Tensor) -> Tensor:
        loss, grads = run()
        ctx.save_for_backward(*grads)
        return loss

    @staticmethod
    def backward(ctx, grad_out: Tensor):
        return (None,) + tuple(grad_out * g for g in ctx.saved_tensors)


class ObjectiveWorkers:
    """``W - 1`` worker processes that share the policy-search objective with the agent's process.

    Args:
        workers: ``W``, processes in all (the agent's included), ``>= 2``.
        threads: torch threads in each worker (use the agent process's count, so every part is computed
            alike).

    Use as a context manager (the workers end with it), or call :meth:`close`.
    """

    def __init__(self, workers: int, threads: int):
        if workers < 2:
            raise ValueError(f"ObjectiveWorkers needs workers >= 2, got {workers}")
        # Plain subprocesses connected over a local socket, not multiprocessing's spawn: that one
        # re-imports the user's main module in every worker (a script without a main guard would start
        # its own training there).
        key = secrets.token_bytes(32)
        self._dir = tempfile.TemporaryDirectory(prefix="spmt-rl-workers-")
        address = os.path.join(self._dir.name, "socket")
        self._conns, self._procs = [], []
        code = "from spmt_rl.agents.workers import _main; _main()"
        with Listener(address, family="AF_UNIX", authkey=key) as listener:
            for _ in range(workers - 1):
                proc = subprocess.Popen([sys.executable, "-c", code, address, str(threads)], stdin=subprocess.PIPE)
                proc.stdin.write(key.hex().encode() + b"\n")
                proc.stdin.close()
                self._procs.append(proc)
                self._conns.append(listener.accept())
        self._active: list = []
        self._local: tuple | None = None

    @property
    def workers(self) -> int:
        return len(self._conns) + 1

    def setup(self, prop: Propagator, start_mean, start_cov, targets: Tensor) -> None:
        """Send the constants of one policy search; the agent keeps the first chunk of ``targets`` `(B, D)`."""
        parts = chunks(len(targets), self.workers)
        self._local = (prop, start_mean, start_cov, targets[parts[0]], len(targets))
        self._active = self._conns[: len(parts) - 1]
        factors = type(prop.factors)(*(t.detach() if t is not None else None for t in prop.factors))
        for conn, part in zip(self._active, parts[1:], strict=True):
            self._send(conn, ("setup", {
                "spec": prop.spec, "policy": prop.policy, "factors": factors,
                "target_cov": prop.target_cov, "horizon": prop.horizon, "compile": prop.compile,
                "target_offsets": prop.target_offsets,
                "start_mean": start_mean, "start_cov": start_cov, "targets": targets[part].clone(),
            }))  # fmt: skip
        for conn in self._active:
            self._recv(conn)

    def objective(self, params: Sequence[Tensor]) -> Tensor:
        """``E_tau[J]`` at the current ``params`` (the policy's, shared with the propagator given to
        :meth:`setup`), differentiable with respect to them; the workers compute their chunks meanwhile."""
        if self._local is None:
            raise RuntimeError("ObjectiveWorkers.objective before setup")
        prop, start_mean, start_cov, local_targets, n = self._local
        params = list(params)

        def run():
            values = [p.detach() for p in params]
            for conn in self._active:
                self._send(conn, ("eval", values))
            try:
                loss, grads = _chunk_cost(prop, start_mean, start_cov, local_targets, params)
            finally:  # every reply is read, even after a failure here or there, so the next message pairs up
                replies = [self._recv(conn) for conn in self._active]
            for reply in replies:
                if reply[0] == "error":
                    raise reply[1]
            for reply in replies:
                loss = loss + reply[1]
                grads = [g + h for g, h in zip(grads, reply[2], strict=True)]
            return loss / n, [g / n for g in grads]

        return _SplitCost.apply(run, *params)

    def _send(self, conn, msg) -> None:
        try:
            _put(conn, msg)
        except (BrokenPipeError, ConnectionResetError, EOFError, OSError):
            raise RuntimeError(self._dead()) from None

    def _recv(self, conn):
        try:
            reply = _get(conn)
        except (EOFError, ConnectionResetError, OSError):
            raise RuntimeError(self._dead()) from None
        if reply[0] == "error":
            reply[1].add_note(f"raised in a policy-search worker process:\n{reply[2]}")
        return reply

    def _dead(self) -> str:
        codes = [p.poll() for p in self._procs]
        return f"a policy-search worker process ended unexpectedly (exit codes {codes})"

    def close(self) -> None:
        """End the workers (idempotent)."""
        for conn in self._conns:
            try:
                _put(conn, ("close",))
            except (BrokenPipeError, ConnectionResetError, EOFError, OSError):
                pass
            conn.close()
        for proc in self._procs:
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        self._conns, self._procs, self._active = [], [], []
        self._dir.cleanup()

    def __enter__(self) -> ObjectiveWorkers:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
