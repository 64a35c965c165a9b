"""Benchmark of GP moment matching: the custom autograd Function against plain autograd.

Cases (D = 6 GP inputs, E = 4 outputs, a batch of B = 5 targets, float64, 2 threads unless --threads):

* ``step``: one call of ``gp_moments_from_factors`` (full GP, with ``inv_kernel``) plus backward,
  with gradients for the input mean/covariance and the factors ``support``, ``beta``,
  ``lengthscales``, ``signal_var`` (what an RBF policy learns; ``inv_kernel`` is held fixed).
* ``chain``: a ``H``-step propagation (H = 40) of a 4-dim state ``x ~ N(m, S)``: the GP input is
  ``z = [x; u]`` with ``u = A x + c_b`` (a fixed linear "policy", ``c_b`` one offset per target),
  the GP predicts a state difference ``delta``, and ``m' = m + M``,
  ``S' = S + V + cov[x, delta] + cov[x, delta]^T`` (``cov[x, delta]`` by the joining rule). The loss
  is the summed expected saturating cost of the states; backward through the whole chain.

Reported per case: median wall time of forward+backward over several repetitions (the two
implementations interleaved in one process so that machine load hits both alike), the peak
resident-memory increase of one forward+backward measured in a fresh subprocess (``VmHWM`` after
resetting it through ``/proc/self/clear_refs``, glibc's mmap threshold pinned so freed tensors go
back to the OS), and for ``step`` the forward-only (no-grad) rate in GFLOP/s next to the float64
GEMM rate measured in the same run. Flop count of the no-grad forward: per output pair
``2 N^2 (D + 2)`` for the exponent GEMM, ``N^2`` for ``exp`` (counted as one flop), ``2 N^2`` for
``Q beta_b`` and ``2 N^2`` more for ``<W_a, Q_aa>`` on the diagonal pairs, times the batch size.

``custom`` is :func:`spmt_rl.moments.gp_moments_from_factors` (argument checks included);
``autograd`` is ``spmt_rl.moments.gp._gp_moments_autograd``, the same formulas with the ``N x N`` work
in plain autograd (no checks). The plain-autograd chain is skipped when its estimated peak memory
(one step's peak times ``H``) exceeds ``--max-autograd-gb``.

Usage: ``python benchmarks/bench_moments.py [--quick] [--sizes N ...] [--threads T] [--max-autograd-gb G]``.
On a shared machine, timings with 2 threads collapse whenever another process competes for the
cores; ``--threads 1`` is more robust there.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import statistics
import subprocess
import sys
import time
from functools import partial

import torch

from spmt_rl.moments import affine_moments, gp_factors, gp_moments_from_factors, join, saturating_cost
from spmt_rl.moments.gp import _gp_moments_autograd

F64 = torch.float64
D_STATE, D_U, E, B = 4, 2, 4, 5
D = D_STATE + D_U
IMPLS = {"custom": gp_moments_from_factors, "autograd": _gp_moments_autograd}


def make_problem(n: int, seed: int = 0) -> dict:
    """A GP dynamics model on ``N`` random transitions, start states and per-target terms."""
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, D, generator=g, dtype=F64)
    y = 0.1 * torch.sin(x @ torch.randn(D, E, generator=g, dtype=F64)) + 1e-3 * torch.randn(
        n, E, generator=g, dtype=F64)
    ls = 1.0 + torch.rand(E, D, generator=g, dtype=F64)
    sv = torch.full((E,), 0.01, dtype=F64)
    f = gp_factors(x, y, ls, sv, torch.full((E,), 1e-4, dtype=F64))
    a = torch.randn(D, D, generator=g, dtype=F64) * 0.1
    return dict(
        support=x, beta=f.beta.detach(), lengthscales=ls, signal_var=sv, inv_kernel=f.inv_kernel.detach(),
        mean=0.3 * torch.randn(B, D, generator=g, dtype=F64), cov=a @ a.T,
        policy=0.3 * torch.randn(D_U, D_STATE, generator=g, dtype=F64),
        offsets=0.3 * torch.randn(B, D_U, generator=g, dtype=F64),
        targets=torch.randn(B, D_STATE, generator=g, dtype=F64),
    )


def _leaves(p: dict) -> dict:
    keys = ("support", "beta", "lengthscales", "signal_var", "mean", "policy", "offsets")
    return {k: (p[k].clone().requires_grad_() if k in keys else p[k]) for k in p}


def step_loss(fn, p: dict) -> torch.Tensor:
    M, V, C = fn(p["mean"], p["cov"], p["support"], p["beta"], p["lengthscales"], p["signal_var"],
                 p["inv_kernel"])
    return M.sum() + V.sum() + C.sum()


def chain_loss(fn, p: dict, horizon: int) -> torch.Tensor:
    m = p["mean"][:, :D_STATE]
    s = p["cov"][:D_STATE, :D_STATE].expand(B, D_STATE, D_STATE)
    weight = torch.eye(D_STATE, dtype=F64)
    total = m.new_zeros(())
    for _ in range(horizon):
        mu, vu, ju = affine_moments(m, s, p["policy"], p["offsets"], solved_cross=True)
        mz, sz = join(m, s, mu, vu, ju)
        M, V, J = fn(mz, sz, p["support"], p["beta"], p["lengthscales"], p["signal_var"], p["inv_kernel"],
                     solved_cross=True)
        cx = (sz @ J)[:, :D_STATE]  # cov[x, delta] = S_{x,z} S_z^{-1} cov[z, delta]
        m, s = m + M, s + V + cx + cx.mT
        s = 0.5 * (s + s.mT)
        total = total + saturating_cost(m, s, p["targets"], weight)[0].sum()
    return total


def run_once(impl: str, case: str, p: dict, horizon: int) -> None:
    fn = IMPLS[impl]
    leaves = _leaves(p)
    loss = step_loss(fn, leaves) if case == "step" else chain_loss(fn, leaves, horizon)
    loss.backward()


def forward_no_grad(impl: str, p: dict) -> None:
    with torch.no_grad():
        step_loss(IMPLS[impl], p)


def forward_flops(n: int) -> float:
    pairs = E * (E + 1) // 2
    return B * (pairs * (2 * n * n * (D + 2) + n * n + 2 * n * n) + E * 2 * n * n)


def median_time(fn, reps: int) -> float:
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def interleaved_times(fns: dict, rounds: int, min_sample_s: float = 0.2) -> dict:
    """Median seconds per call of each function, timed in alternating rounds.

    Each sample repeats a function enough times to last about ``min_sample_s``, so that short
    calls are not dominated by timer and scheduling noise; alternating the functions makes a
    change of machine load hit all of them alike.
    """
    inner = {}
    for name, fn in fns.items():
        fn()  # warm-up
        inner[name] = max(1, round(min_sample_s / max(median_time(fn, 1), 1e-6)))
    samples = {name: [] for name in fns}
    for _ in range(rounds):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            for _ in range(inner[name]):
                fn()
            samples[name].append((time.perf_counter() - t0) / inner[name])
    return {name: statistics.median(v) for name, v in samples.items()}


def gemm_gflops(reps: int) -> float:
    a = torch.randn(1024, 1024, dtype=F64)
    a @ a
    return 2 * 1024**3 / median_time(lambda: a @ a, reps) / 1e9


# ------------------------------------------------------------------------------ memory subprocess
def _status_mb(key: str) -> float:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith(key + ":"):
                return int(line.split()[1]) / 1024
    raise KeyError(key)


def child(impl: str, case: str, n: int, horizon: int) -> None:
    """Print the peak RSS increase (MB) of one forward+backward after a warm-up run."""
    p = make_problem(n)
    run_once(impl, case, p, min(horizon, 2))  # warm-up: thread pools, lazy initialisation
    gc.collect()
    with open("/proc/self/clear_refs", "w") as fh:
        fh.write("5")  # reset VmHWM to the current RSS
    base = _status_mb("VmRSS")
    run_once(impl, case, p, horizon)
    print(json.dumps({"peak_mb": _status_mb("VmHWM") - base}))


def peak_memory_mb(impl: str, case: str, n: int, horizon: int) -> float:
    env = dict(os.environ, MALLOC_MMAP_THRESHOLD_="131072", MALLOC_TRIM_THRESHOLD_="131072")
    out = subprocess.run([sys.executable, __file__, "--child", impl, case, str(n), str(horizon)],
                         check=True, capture_output=True, text=True, env=env).stdout
    return json.loads(out.strip().splitlines()[-1])["peak_mb"]


# ------------------------------------------------------------------------------------------ main
COLUMNS = (("case", "<9"), ("N", ">5"), ("impl", ">10"), ("fwd+bwd ms", ">12"), ("speedup", ">9"),
           ("peak MB", ">10"), ("mem ratio", ">10"), ("fwd ms", ">9"), ("fwd GFLOP/s", ">12"))


def bench_case(kind: str, n: int, horizon: int, rounds: int, max_autograd_gb: float) -> list[list[str]]:
    """Table rows (one per implementation) for one case and size."""
    p = make_problem(n)
    steps = 1 if kind == "step" else horizon
    mem = {"custom": peak_memory_mb("custom", kind, n, steps)}
    est_gb = peak_memory_mb("autograd", "step", n, 1) * steps / 1024
    mem["autograd"] = peak_memory_mb("autograd", kind, n, steps) if est_gb <= max_autograd_gb else None
    impls = [impl for impl in IMPLS if mem[impl] is not None]
    times = interleaved_times({impl: partial(run_once, impl, kind, p, horizon) for impl in impls}, rounds)
    fwd = {}
    if kind == "step":
        fwd = interleaved_times({impl: partial(forward_no_grad, impl, p) for impl in IMPLS}, rounds)
    case = "step" if kind == "step" else f"chain{horizon}"
    rows = []
    for impl in IMPLS:
        if mem[impl] is None:
            rows.append([case, str(n), impl, f"skipped: estimated peak {est_gb:.1f} GB > --max-autograd-gb"])
            continue
        row = [case, str(n), impl, f"{times[impl] * 1e3:.1f}"]
        row.append(f"{times['autograd'] / times[impl]:.2f}x" if "autograd" in times else "-")
        row.append(f"{mem[impl]:.1f}")
        row.append(f"{mem['autograd'] / max(mem[impl], 1e-9):.1f}x" if mem["autograd"] is not None else "-")
        if kind == "step":
            row += [f"{fwd[impl] * 1e3:.2f}", f"{forward_flops(n) / fwd[impl] / 1e9:.2f}"]
        rows.append(row)
    return rows


def format_row(row: list[str]) -> str:
    if len(row) == 4 and row[3].startswith("skipped"):
        return "".join(f"{c:{fmt}}" for c, (_, fmt) in zip(row[:3], COLUMNS[:3], strict=True)) + "  " + row[3]
    return "".join(f"{c:{fmt}}" for c, (_, fmt) in zip(row, COLUMNS, strict=False))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="N in {100, 300}, a 10-step chain, fewer rounds")
    parser.add_argument("--sizes", type=int, nargs="+", help="override the list of N")
    parser.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    parser.add_argument("--child", nargs=4, help=argparse.SUPPRESS)
    parser.add_argument("--max-autograd-gb", type=float, default=6.0,
                        help="skip the plain-autograd chain when its estimated peak memory exceeds this")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.child:
        impl, kind, n, horizon = args.child
        child(impl, kind, int(n), int(horizon))
        return
    sizes = args.sizes or ((100, 300) if args.quick else (100, 300, 700))
    horizon = 10 if args.quick else 40
    rounds = 3 if args.quick else 7
    print(f"float64, torch {torch.__version__}, {torch.get_num_threads()} threads; D={D}, E={E}, batch={B}; "
          f"float64 GEMM (1024^3): {gemm_gflops(rounds):.1f} GFLOP/s; load average {os.getloadavg()[0]:.2f}")
    header = format_row([name for name, _ in COLUMNS])
    print(header)
    print("-" * len(header))
    for kind in ("step", "chain"):
        for n in sizes:
            for row in bench_case(kind, n, horizon, rounds, args.max_autograd_gb):
                print(format_row(row), flush=True)


if __name__ == "__main__":
    main()
