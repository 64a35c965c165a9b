"""Benchmark of the policy-search objective: ``J(theta)`` and ``dJ/dtheta`` for the cart-pole.

One evaluation is what L-BFGS calls hundreds of times per policy search: the moment-matching
rollout of the policy through the GP dynamics model over ``H = 40`` steps for every training
target (one batch), the summed expected costs averaged over the targets, and the backward pass to
the policy parameters. The model is a GP fitted to random-action cart-pole rollouts (GP inputs
``x, x_dot, theta_dot, sin theta, cos theta, u``: ``D = 6``, ``E = 4`` outputs), as in a real run.

Cases: ``N in {200, 700}`` transitions (700 is above the sparse threshold: SGPR with ``M = 300``
inducing inputs, so the moment matching runs on 300 support points), ``{1, 5}`` targets, policy
affine or RBF (100 basis functions). The first row (N = 200, 1 target, affine) is the case that was
compared with the original MATLAB PILCO under GNU Octave (``docs/results/benchmarks.md``); that
comparison needs both programs timed in the same run, so this script prints no ratio against it.

Per case: median and minimum wall time of J + dJ over ``--repeats`` evaluations (after one warm-up),
the minimum process CPU time of one evaluation (all threads; on a shared virtual machine this is less
disturbed by other tenants than the wall time, and with ``--threads 1`` it compares versions fairly), the
peak memory of one evaluation, measured before all timings (tracemalloc cannot see torch's allocations, so:
``VmHWM`` of this process after resetting it through ``/proc/self/clear_refs``, with glibc set to return
freed tensors to the OS; the timings then run with the allocator's steady state, see :func:`set_malloc`),
and the bound. The bound: the float64 GEMM rate and ``torch.exp2`` throughput (the kernel's
exponential; ``torch.exp``'s is printed beside it) are measured right before each timed evaluation (and
once at the start, printed in the header); one evaluation needs
``n_exp`` kernel exponentials (the ``N x N`` matrices of the output pairs ``a <= b`` of the dynamics GP and of
the RBF policy, formed in the forward and, for the GP's ``inv_kernel`` diagonal pairs, never again) and
``n_flop`` GEMM flops (the exponent GEMM ``2 N^2 (D + 2)``, the forward contractions and the backward's
``2 N^2 (2 (D + 1))`` products per pair); ``bound_s = n_exp / exp2_rate + n_flop / gemm_rate`` (the median
over the repeats) and ``x_bound = time / bound_s``.

With ``--compile`` the propagation steps run through ``torch.compile`` (the agent's ``compile=True``); the
warm-up evaluation, which compiles, is not timed, and its time is printed apart (``first s``).

With ``--workers W`` the multi-target cases are timed again with the objective split over ``W``
processes (the agent's ``search_workers``; the training targets shared out, see
:mod:`spmt_rl.agents.workers`), against the bound shared by ``W`` cores.

Usage: ``python benchmarks/bench_propagation.py [--quick] [--repeats R] [--threads T] [--workers W]
[--compile] [--device D] [--json FILE]``.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import statistics
import sys
import time
import warnings
from dataclasses import asdict, dataclass

import numpy as np
import torch

F64 = torch.float64
H = 40


@dataclass
class Case:
    n: int
    targets: int
    policy: str

    @property
    def name(self) -> str:
        return f"N={self.n} targets={self.targets} {self.policy}"


CASES = [Case(200, 1, "affine"), Case(200, 5, "affine"), Case(200, 1, "rbf"), Case(200, 5, "rbf"),
         Case(700, 1, "affine"), Case(700, 5, "affine"), Case(700, 1, "rbf"), Case(700, 5, "rbf")]
QUICK = [Case(200, 1, "affine"), Case(200, 5, "rbf"), Case(700, 5, "rbf")]
TARGETS = {1: [0.0], 5: [-1.0, -0.5, 0.0, 0.5, 1.0]}


DEVICE = torch.device("cpu")  # set from --device in main()
COMPILE = False  # set from --compile in main()


def _sync() -> None:
    """Wait for the device's queued work (timings on a GPU)."""
    if DEVICE.type == "cuda":
        torch.cuda.synchronize(DEVICE)


def make_agent(case: Case, seed: int = 0):
    """An agent whose GP is fitted to ``case.n`` random-action transitions, policy parameters perturbed."""
    import gymnasium as gym

    import spmt_rl  # noqa: F401
    from spmt_rl.agents import SPMTPILCO

    env = gym.make("SPMTCartPole-v0")
    xi = np.diag([0.1**2, 0, 0, 0]) if case.targets > 1 else None
    agent = SPMTPILCO(env, TARGETS[case.targets], xi, policy=case.policy, horizon=H, seed=seed, progress=False,
                      device=DEVICE,
                      gp_iters=30)
    while sum(len(r["states"]) for r in agent.rollouts) < case.n:
        agent.rollouts.append(agent._rollout(agent.training_targets[0], random_actions=True))
    X, Y = agent._dataset()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        agent.model.fit(X[: case.n], Y[: case.n])
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in agent.policy.parameters():
            p.add_(0.1 * torch.randn(p.shape, generator=g, dtype=F64).to(DEVICE))
    return agent


def evaluate(agent, prop) -> float:
    """One J + dJ/dtheta (gradients accumulate into the policy's .grad, as in L-BFGS's closure)."""
    agent.policy.zero_grad()
    loss, _ = agent.objective(prop)
    loss.backward()
    return loss.item()


def counts(agent) -> tuple[float, float]:
    """Kernel exponentials and GEMM flops of one J + dJ (see the module docstring)."""
    f = agent.model.factors()
    n, d = f.support.shape
    e = f.beta.shape[0]
    b = len(agent.training_targets)
    n_exp = 0.0
    n_flop = 0.0
    pairs_gp = e * (e + 1) / 2
    n_exp += pairs_gp * n * n
    # forward: exponent GEMM + x^T Q products (2 (D + 1) columns, both sides); diagonal pairs with W twice
    n_flop += pairs_gp * 2 * n * n * (d + 2) + (pairs_gp + e) * 2 * n * n * 2 * (d + 1)
    pol = agent.policy
    if hasattr(pol, "centres"):
        k, p = pol.centres.shape
        fo = pol.output_dim
        pairs_pol = fo * (fo + 1) / 2
        n_exp += pairs_pol * k * k
        n_flop += pairs_pol * (2 * k * k * (p + 2) + 2 * k * k * 2 * (p + 1))
    return n_exp * b * H, n_flop * b * H


def gemm_rate(threads: int) -> float:
    a = torch.randn(1024, 1024, dtype=F64, device=DEVICE)
    c = a @ a
    _sync()
    t0 = time.perf_counter()
    reps = 5
    for _ in range(reps):
        torch.mm(a, a, out=c)
    _sync()
    return reps * 2 * 1024**3 / (time.perf_counter() - t0)


def exp_rate(fn=torch.exp) -> float:
    """Elements per second of ``fn`` (``torch.exp`` or ``torch.exp2``) on 4 M float64 values."""
    x = -20 * torch.rand(2**22, dtype=F64, device=DEVICE)
    y = torch.empty_like(x)
    fn(x, out=y)
    reps = 10
    _sync()
    t0 = time.perf_counter()
    for _ in range(reps):
        fn(x, out=y)
    _sync()
    return reps * x.numel() / (time.perf_counter() - t0)


def _status_mb(key: str) -> float:
    """A ``/proc/self/status`` memory field (``VmHWM``, ``VmRSS``) in MB."""
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith(key + ":"):
                return int(line.split()[1]) / 1024
    return float("nan")


def peak_mb(fn) -> float:
    """Peak resident-memory increase of ``fn()`` (Linux; NaN elsewhere).

    Free heap memory is handed back first (``malloc_trim``), so that what ``fn`` allocates is counted even
    where an earlier case left freed blocks in the heap that ``fn`` would otherwise reuse unseen.
    """
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
    except OSError:
        return float("nan")
    base = _status_mb("VmRSS")
    fn()
    return _status_mb("VmHWM") - base


def prepare_case(case: Case):
    """The case's agent, a function doing one J + dJ, warmed up once, and the warm-up's time (it compiles)."""
    agent = make_agent(case)
    prop = agent._propagator(compile=COMPILE)
    t0 = time.perf_counter()
    evaluate(agent, prop)  # warm-up
    return agent, (lambda: evaluate(agent, prop)), time.perf_counter() - t0


def time_case(case: Case, agent, one_eval, repeats: int) -> dict:
    """``repeats`` timed evaluations, each right after a measurement of the GEMM and exp2 rates, so that the
    bound is measured under the same machine conditions as the evaluation beside it (on a shared virtual
    machine both drift by 10 % and more within minutes); ``x_bound`` is the median time over the median
    bound."""
    n_exp, n_flop = counts(agent)
    times, cpu, bounds = [], [], []
    for _ in range(repeats):
        bounds.append(n_exp / exp_rate(torch.exp2) + n_flop / gemm_rate(torch.get_num_threads()))
        t0, c0 = time.perf_counter(), time.process_time()
        loss = one_eval()
        _sync()
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    t, bound = statistics.median(times), statistics.median(bounds)
    return {**asdict(case), "support": int(agent.model.factors().support.shape[0]), "J": loss, "time_s": t,
            "min_s": min(times), "cpu_s": min(cpu), "n_exp": n_exp, "n_flop": n_flop, "bound_s": bound,
            "bounds_s": bounds, "times_s": times, "x_bound": t / bound}


def time_split(cases, prepared, rows, workers: int, repeats: int) -> None:
    """Time the multi-target cases with :class:`~spmt_rl.agents.workers.ObjectiveWorkers` (``workers``
    processes of this process's thread count) and add ``split_s``, ``split_speedup`` and ``split_x_bound``
    (against the bound shared by ``workers`` cores) to their rows."""
    from spmt_rl.agents.workers import ObjectiveWorkers

    print(f"\nobjective split over {workers} processes of {torch.get_num_threads()} thread(s):")
    print(f"{'case':<28} {'1 proc s':>8} {f'{workers} proc s':>8} {'speed-up':>8} {'x bound/' + str(workers):>10}")
    with ObjectiveWorkers(workers, torch.get_num_threads()) as pool:
        for case, (agent, *_), r in zip(cases, prepared, rows, strict=True):
            if case.targets < 2:
                continue
            prop = agent._propagator(compile=COMPILE)
            params = [p for p in agent.policy.parameters() if p.requires_grad]
            pool.setup(prop, agent.spec.start_mean, agent.spec.start_cov, agent.target_states)

            def one(pool=pool, params=params, agent=agent):
                agent.policy.zero_grad()
                loss = pool.objective(params)
                loss.backward()
                return loss.item()

            one()  # warm-up
            times = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                one()
                times.append(time.perf_counter() - t0)
            t = statistics.median(times)
            r.update(split_workers=workers, split_s=t, split_speedup=r["time_s"] / t,
                     split_x_bound=t / (r["bound_s"] / workers))
            print(f"{case.name:<28} {r['time_s']:>8.3f} {t:>8.3f} {r['split_speedup']:>8.2f} "
                  f"{r['split_x_bound']:>10.1f}", flush=True)


def set_malloc(release: bool) -> None:
    """glibc's allocator for the two phases (Linux; a no-op elsewhere).

    ``release=True``: freed blocks of 64 KiB or more go back to the OS at once (``M_MMAP_THRESHOLD``), so a
    ``VmHWM`` delta measures what one evaluation holds; but then every large tensor pays first-touch page
    faults, which for a multi-MB ``Q`` block cost as much as its GEMM. ``release=False`` (for the timings):
    blocks up to 32 MiB come from the heap and freed memory stays there (``M_TRIM_THRESHOLD`` 1 GiB), the
    steady state glibc's adaptive thresholds reach in a long policy search.
    """
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return
    if release:
        libc.mallopt(-3, 64 * 1024)  # M_MMAP_THRESHOLD
    else:
        libc.mallopt(-3, 32 * 2**20)
        libc.mallopt(-1, 2**30)  # M_TRIM_THRESHOLD


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="two cases only")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    ap.add_argument("--device", default="cpu", help="where the agent computes (e.g. cuda; default cpu)")
    ap.add_argument("--workers", type=int, default=1,
                    help="also time the multi-target cases with the objective split over this many processes")
    ap.add_argument("--compile", action="store_true", help="propagation steps through torch.compile")
    ap.add_argument("--json", default=None, help="also write the results to this file")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    global DEVICE, COMPILE
    DEVICE = torch.device(args.device)
    COMPILE = args.compile
    # the kernel takes its exponentials as exp2 (spmt_rl.moments._kernel.LOG2E), so exp2's rate is the bound's
    gemm, exp_plain, expr = gemm_rate(torch.get_num_threads()), exp_rate(torch.exp), exp_rate(torch.exp2)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {os.cpu_count()} CPUs; "
          f"float64 GEMM {gemm / 1e9:.1f} GFLOP/s, exp2 {expr / 1e9:.3f} G elements/s "
          f"(exp {exp_plain / 1e9:.3f}; exp2/exp = {expr / exp_plain:.2f}); "
          f"propagation {'compiled' if COMPILE else 'eager'}")
    rows = []
    head = (f"{'case':<28} {'support':>7} {'time s':>8} {'min s':>8} {'cpu s':>7} {'peak MB':>8} {'exp (M)':>8} "
            f"{'GFLOP':>7} {'bound s':>8} {'x bound':>8} {'first s':>8}")
    print(head)
    cases = QUICK if args.quick else CASES
    set_malloc(release=True)  # memory first (see there)
    prepared = []
    for case in cases:
        agent, one_eval, first = prepare_case(case)
        prepared.append((agent, one_eval, peak_mb(one_eval), first))
    set_malloc(release=False)
    for case, (agent, one_eval, peak, first) in zip(cases, prepared, strict=True):
        r = {**time_case(case, agent, one_eval, args.repeats), "peak_mb": peak, "first_s": first}
        rows.append(r)
        print(f"{case.name:<28} {r['support']:>7} {r['time_s']:>8.3f} {r['min_s']:>8.3f} {r['cpu_s']:>7.3f} "
              f"{r['peak_mb']:>8.1f} {r['n_exp'] / 1e6:>8.1f} {r['n_flop'] / 1e9:>7.2f} {r['bound_s']:>8.3f} "
              f"{r['x_bound']:>8.2f} {r['first_s']:>8.1f}",
              flush=True)
    if args.workers > 1:
        time_split(cases, prepared, rows, args.workers, args.repeats)
    base = {(r["n"], r["policy"]): r["time_s"] for r in rows if r["targets"] == 1}
    for r in rows:
        if r["targets"] > 1 and (r["n"], r["policy"]) in base:
            print(f"N={r['n']} {r['policy']}: {r['targets']} targets cost "
                  f"{r['time_s'] / base[(r['n'], r['policy'])]:.2f}x one target")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"torch": torch.__version__, "threads": torch.get_num_threads(), "compile": COMPILE,
                       "gemm_flops": gemm,
                       "exp2_per_s": expr, "exp_per_s": exp_plain, "cases": rows}, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
