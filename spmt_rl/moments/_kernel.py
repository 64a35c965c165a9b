"""The hot kernel of GP moment matching: contractions of ``exp(p_i . r_j)`` matrices, pair-major.

For each output pair ``k = (a, b)`` the second moments of GP moment matching need

    out1[k] = beta_a^T Q_k beta_b            and, on the diagonal pairs,   out2[a] = <W_a, Q_aa>,
    Q_k[i, j] = exp(alpha_k[i] + gamma_k[j] + P_k[i] . R_k[j]) = exp(p_k[i] . r_k[j])

given as ``p = [P, alpha]`` and ``r = [R, gamma]`` (see :func:`spmt_rl.moments.gp._pair_factors`).
``Q`` is ONE GEMM of the rows ``[P, alpha, 1]`` and ``[R, 1, gamma]`` and one in-place ``exp`` (taken as
``exp2`` of the exponent times ``log2 e``, see :data:`LOG2E`).

Layout: everything is *pair-major*, ``p, r: (K, B, N, D + 1)`` for ``K`` pairs and ``B`` batch
elements, with the ``E`` diagonal pairs ``(a, a)`` first (pair ``a`` is ``(a, a)``, see
:func:`pair_order`), so that a group of pairs is a slice (a view, never a gather) and the
weights ``beta_a``, ``beta_b`` come per pair as ``(K, N)``.

:class:`ExpPairContract` never keeps an ``N x N`` matrix alive beyond the pairs being processed.
Its backward needs only ``N x (D + 1)`` products of ``Q`` with the inputs: with
``H = Q * (g1 beta_a beta_b^T + g2 W)`` the gradients are ``dalpha = H 1``, ``dP = H R``,
``dgamma = H^T 1``, ``dR = H^T P``, which expand to ``g1 * beta_a * (Q [beta_b R, beta_b]) +
g2 * ((Q * W) [R, 1])`` and the transposed counterparts. Those products do not depend on the
incoming gradients ``g1``, ``g2`` (scalars per pair and batch element), so the forward computes
them while ``Q`` is at hand (``O(K B N D)`` memory) and the backward is ``O(K B N D)`` work. Only the
gradient with respect to ``inv_kernel`` (``sum_batch g2 * Q_aa``, an ``N x N`` object itself)
recomputes ``Q_aa``, one diagonal pair at a time.

Two implementations of the forward, with the same outputs (the same layout and padding of the saved
products, so one backward serves both):

* **C++** (``_exp_pair.cpp``, CPU float64, ``D + 1 <= 16``): per ``(pair, batch element)`` unit, ``Q`` is
  formed in tiles of 8 rows x 128 columns that stay in L1 while every product they contribute to
  (``out1``, ``out2`` and the backward's products) is accumulated, so no ``N x N`` matrix goes to memory;
  a vectorised ``exp2`` of its own (table of ``2^(j/16)`` and a degree-6 polynomial, about 1 ulp, the
  scalar ``exp2`` outside ``|y| <= 1020``), FMA loops, and for ``symmetric_diagonal`` only the upper
  triangle of tiles of the diagonal pairs (their transposes stand in for the lower one). Units run in
  parallel over torch's intra-op threads (``torch.set_num_threads``); each is computed whole by one
  thread, so the results are bitwise the same for any thread count. They agree with the torch forward to
  rounding (about ``1e-15`` relative), not bitwise.
* **torch** (:func:`_forward_torch`): blocks of pairs through ``bmm`` and ``exp2_``; used for anything else
  (other devices and dtypes) and whenever the C++ one is unavailable.

The same library holds the ``O(N D^2)`` rows of GP moment matching with constant factors (the dynamics
model during policy search): the mean terms and the rows ``p``, ``r`` above, built from the support points
and the input mean, and their backward passes, one loop over the support points per unit where the torch
composition makes some forty operator calls on ``(pairs, batch, N, D)`` tensors (:func:`gp_rows_extension`;
the torch functions they replace, in :mod:`spmt_rl.moments.gp`, stay as the fallback and the reference).

The C++ library is compiled on first use (never at import) with ``torch.utils.cpp_extension.load``,
flags :data:`_CFLAGS` (``-O3 -march=native -ffp-contract=fast -fopenmp``), into torch's extension
directory (``$TORCH_EXTENSIONS_DIR``, by default ``~/.cache/torch_extensions``) under a name that hashes
the CPU's flags, the torch version and the source, so a cache shared between machines never serves another
CPU's build, nor another version's; later processes load the cached library. It needs a C++ compiler and
``ninja`` (the ``fast`` extra: ``pip install spmt-rl[fast]``). If either is missing or the build fails,
one warning is logged and the torch code runs; ``SPMT_RL_NO_EXTENSION=1`` in the environment selects the
torch code without trying (read at every call). :func:`extension_available` says which is in use.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import platform
import shutil
import threading
from pathlib import Path

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

Pairs = tuple[tuple[int, int], ...]

_log = logging.getLogger(__name__)

# The C++ forward (see the module docstring): its source, compiler flags and the environment switch.
_SOURCE = Path(__file__).with_name("_exp_pair.cpp")
_CFLAGS = ["-O3", "-march=native", "-ffp-contract=fast", "-fopenmp"]
NO_EXTENSION_ENV = "SPMT_RL_NO_EXTENSION"
_MAX_COLUMNS = 16  # the largest D + 1 the C++ forward is compiled for
_ext_lock = threading.Lock()
_ext: dict = {}  # "op": the C++ operators, or None once their build failed

# The N x N matrices of as many output pairs as fit in this many bytes are formed at once.
_BLOCK_BYTES = 8 * 2**20

# exp(x) = exp2(x log2 e): the scale is folded into the GEMM's left factor, an O(N D) pass. Which of torch's
# float64 exp and exp2 is faster depends on the CPU (benchmarks/bench_propagation.py prints both rates;
# docs/history.md#propagation-speed has the measurements). The extra rounding (relative
# |x| 2^-53 at exponent x) is of the order of the GEMM's own rounding of the exponent, so the result is as
# exact as the plain exp of the same GEMM.
LOG2E = 1.4426950408889634


def extension_available() -> bool:
    """Whether :class:`ExpPairContract` runs its forward in C++ (building the extension on the first call).

    False when ``SPMT_RL_NO_EXTENSION=1`` is set or the build is impossible or failed (then the pure-torch
    forward runs; a warning was logged once).
    """
    return _extension() is not None


def _extension():
    """The C++ operators ``torch.ops.spmt_rl_exp_pair`` (``forward``, and the GP rows of
    :func:`gp_rows_extension`), or None (disabled, or unavailable)."""
    if os.environ.get(NO_EXTENSION_ENV) == "1":
        return None
    if "op" not in _ext:
        with _ext_lock:
            if "op" not in _ext:
                _ext["op"] = _build_extension()
    return _ext["op"]


def _build_extension():
    """JIT-compiles and loads ``_exp_pair.cpp`` (cached in torch's extension directory); None on failure."""
    try:
        from torch.utils import cpp_extension

        with _ninja_on_path():
            cpp_extension.load(name=_extension_name(), sources=[str(_SOURCE)], extra_cflags=_CFLAGS,
                               extra_ldflags=["-fopenmp"], is_python_module=False)
        _register_fakes()
        return torch.ops.spmt_rl_exp_pair
    except Exception as exc:  # noqa: BLE001 - any failure (no compiler, no ninja, build error) means fallback
        last = (str(exc).strip().splitlines() or [""])[-1]
        _log.warning("spmt_rl.moments: C++ kernel unavailable, using the torch forward (%s: %s)",
                     type(exc).__name__, last)
        return None


def _register_fakes() -> None:
    """Shape-only implementations of the C++ operators, so that ``torch.compile`` traces through them (the
    compiled propagation step, :class:`~spmt_rl.agents.propagation.Propagator` with ``compile=True``). Each
    gives the shapes, dtype and device its kernel allocates (``tests/test_compile.py`` checks them with
    ``torch.library.opcheck``)."""
    lib = "spmt_rl_exp_pair::"

    def forward(p, r, beta_a, beta_b, inv_kernel, e, need_grad, symmetric_diagonal, f):
        k, b, n, _ = p.shape
        uv = p.new_empty((k, b, 2 * f, n) if need_grad else (0,))
        uvw = p.new_empty((e, b, 2 * f, n) if need_grad and inv_kernel is not None else (0,))
        return p.new_empty((k, b)), p.new_empty((e, b)), uv, uvw

    def pair_rows(support, mean, inv_l2, log_sv, g, logdet, pair_a, pair_b):
        shape = (pair_a.shape[0], mean.shape[0], support.shape[0], support.shape[1] + 1)
        return support.new_empty(shape), support.new_empty(shape)

    def pair_rows_backward(support, mean, inv_l2, g, p, g1, g2, beta_a, beta_b, uv, uvw, pair_a, pair_b, e, f):
        k, b, d = pair_a.shape[0], mean.shape[0], support.shape[1]
        return support.new_empty((k, b, d)), support.new_empty((k, b, d, d)), support.new_empty((k, b))

    def mean_rows(support, mean, inv_l, log_sv, beta, chol):
        b, e, (n, d) = mean.shape[0], inv_l.shape[0], support.shape
        return support.new_empty((b, e)), support.new_empty((b, e, d)), support.new_empty((b, e, n))

    def mean_rows_backward(support, mean, inv_l, ci, bq, g_t, g_mu):
        b, e, d = mean.shape[0], inv_l.shape[0], support.shape[1]
        return support.new_empty((b, e, d)), support.new_empty((b, e, d, d)), support.new_empty((b, e))

    for fn in (forward, pair_rows, pair_rows_backward, mean_rows, mean_rows_backward):
        torch.library.register_fake(lib + fn.__name__, fn)


def _extension_name() -> str:
    """The build's name: ``-march=native`` binaries are specific to the CPU (and torch), so the name
    carries a hash of both, and a cache directory shared between machines never serves a foreign one; and of
    the source, so that another version of the package never rebuilds over a library a running process has
    loaded; and of where the source and torch are installed, which the build's commands name, so that two
    installs on one machine (two clones, two virtual environments) each keep their build instead of
    rebuilding over each other's."""
    flags = ""
    with contextlib.suppress(OSError):
        flags = next((ln for ln in Path("/proc/cpuinfo").read_text().splitlines() if ln.startswith("flags")), "")
    key = "|".join([torch.__version__, platform.machine(), platform.processor(), flags, " ".join(_CFLAGS),
                    hashlib.sha1(_SOURCE.read_bytes()).hexdigest(), str(_SOURCE), str(Path(torch.__file__).parent)])
    return "spmt_rl_exp_pair_" + hashlib.sha1(key.encode()).hexdigest()[:12]


@contextlib.contextmanager
def _ninja_on_path():
    """``PATH`` with the ``ninja`` package's binary directory appended while building, when ``ninja`` is
    not on ``PATH`` already (an environment's scripts directory need not be)."""
    old = os.environ.get("PATH", "")
    try:
        if shutil.which("ninja") is None:
            with contextlib.suppress(ImportError):
                import ninja

                os.environ["PATH"] = old + os.pathsep + ninja.BIN_DIR
        yield
    finally:
        os.environ["PATH"] = old


def _extension_fits(p: Tensor, r: Tensor, beta_a: Tensor, beta_b: Tensor, inv_kernel: Tensor | None) -> bool:
    """Whether the C++ forward takes these inputs: CPU float64, at most ``_MAX_COLUMNS`` columns."""
    tensors = (p, r, beta_a, beta_b) + ((inv_kernel,) if inv_kernel is not None else ())
    return (p.shape[-1] <= _MAX_COLUMNS
            and all(t.device.type == "cpu" and t.dtype == torch.float64 for t in tensors))


def pair_order(e: int) -> Pairs:
    """The ``E(E+1)/2`` output pairs ``(a, b)``, ``a <= b``: the diagonal ``(0, 0) .. (E-1, E-1)`` first,
    then the others row by row."""
    return tuple((a, a) for a in range(e)) + tuple((a, b) for a in range(e) for b in range(a + 1, e))


def _groups(k_pairs: int, e: int, bytes_per_pair: int) -> list[tuple[int, int, bool]]:
    """Slices ``(k0, k1, diagonal)`` of the pair axis: the diagonal pairs, then the others, in blocks."""
    size = max(1, _BLOCK_BYTES // bytes_per_pair)
    out = []
    for lo, hi, diag in ((0, e, True), (e, k_pairs, False)):
        out += [(k, min(k + size, hi), diag) for k in range(lo, hi, size)]
    return out


class ExpPairContract(torch.autograd.Function):
    """``(out1: (K, B), out2: (E, B))`` from ``p, r: (K, B, N, D + 1)``, ``beta_a, beta_b: (K, N)`` and ``W``.

    ``out1[k]`` is ``beta_a[k]^T Q_k beta_b[k]``; ``out2[a]`` is ``<W_a, Q_aa>`` for the diagonal pair
    ``a`` (zeros when ``inv_kernel`` ``W: (E, N, N)`` is None). The first ``e`` pairs are the diagonal
    ones; ``symmetric_diagonal`` promises that their ``Q`` are symmetric (true for GP moment matching,
    where ``R = P`` and ``gamma = alpha`` up to a constant there; ``W`` is symmetric too), which lets
    one GEMM give both sides' products. ``need_grad`` tells the forward to precompute the backward's
    products (False for pure evaluation).

    The forward is the C++ one when available, else :func:`_forward_torch` (see the module docstring). The
    torch forward forms the products as ``x^T Q`` (a ``(D, N) x (N, N)`` GEMM), several times faster with
    CPU BLAS than the equivalent tall-skinny ``Q x``; both save them in that transposed layout.
    """

    @staticmethod
    def forward(ctx, p: Tensor, r: Tensor, beta_a: Tensor, beta_b: Tensor, inv_kernel: Tensor | None, e: int,
                need_grad: bool, symmetric_diagonal: bool = False):
        out1, out2, uv, uvw, f = contract_forward(p, r, beta_a, beta_b, inv_kernel, e, need_grad, symmetric_diagonal)
        ctx.e, ctx.f = e, f
        ctx.has_w = inv_kernel is not None
        if need_grad:
            ctx.save_for_backward(p, r, beta_a, beta_b, inv_kernel, uv, uvw)
        return out1, out2

    @staticmethod
    @once_differentiable
    def backward(ctx, g1: Tensor, g2: Tensor):
        p, r, beta_a, beta_b, inv_kernel, uv, uvw = ctx.saved_tensors
        e, f, d = ctx.e, ctx.f, p.shape[-1] - 1
        gp, gr = contract_backward(g1, g2 if ctx.has_w else None, beta_a, beta_b, uv, uvw, e, f, d)
        gba = gbb = gw = None
        if ctx.needs_input_grad[2]:
            gba = (g1[..., None] * uv[:, :, d]).sum(1)
        if ctx.needs_input_grad[3]:
            gbb = (g1[..., None] * uv[:, :, f + d]).sum(1)
        if ctx.has_w and ctx.needs_input_grad[4]:
            gw = _inv_kernel_grad(p, r, g2, inv_kernel.shape)
        return gp, gr, gba, gbb, gw, None, None, None


def contract_forward(p: Tensor, r: Tensor, beta_a: Tensor, beta_b: Tensor, inv_kernel: Tensor | None, e: int,
                     need_grad: bool, symmetric_diagonal: bool):
    """The forward of :class:`ExpPairContract` outside autograd: ``(out1, out2, uv, uvw, f)``, by the C++
    forward when it takes the inputs, else :func:`_forward_torch` (``uv``, ``uvw``: the backward's
    products, None unless ``need_grad``; ``f``: their padded row count)."""
    f = _padded(p.shape[-1])  # rows per block of products: [x, 1] padded with zero columns
    op = _extension() if _extension_fits(p, r, beta_a, beta_b, inv_kernel) else None
    if op is None:
        out1, out2, uv, uvw = _forward_torch(p, r, beta_a, beta_b, inv_kernel, e, need_grad, symmetric_diagonal)
    else:
        out1, out2, uv, uvw = op.forward(p, r, beta_a, beta_b, inv_kernel, e, need_grad, symmetric_diagonal, f)
        uv = uv if need_grad else None
        uvw = uvw if need_grad and inv_kernel is not None else None
    return out1, out2, uv, uvw, f


def gp_rows_extension(d: int, *tensors: Tensor):
    """The C++ operators when they take ``D = d`` input dims and ``tensors`` (CPU float64, ``D + 1 <= 16``),
    else None: GP moment matching's rows ``mean_rows``, ``pair_rows`` and their backward passes
    ``mean_rows_backward``, ``pair_rows_backward`` (what they compute: :func:`spmt_rl.moments.gp._mean_rows`,
    :func:`~spmt_rl.moments.gp._pair_rows` and their ``_backward`` functions, which compute the same in torch)."""
    if d + 1 > _MAX_COLUMNS or not all(t.device.type == "cpu" and t.dtype == torch.float64 for t in tensors):
        return None
    return _extension()


def contract_backward(g1: Tensor, g2: Tensor | None, beta_a: Tensor, beta_b: Tensor, uv: Tensor, uvw: Tensor | None,
                      e: int, f: int, d: int) -> tuple[Tensor, Tensor]:
    """``(d/dp, d/dr)``, each `(K, B, N, D + 1)` (``[dP, dalpha]`` and ``[dR, dgamma]``), from the gradients
    ``g1: (K, B)`` of ``out1`` and ``g2: (E, B)`` of ``out2`` (None: no ``W`` term) and the forward's products."""
    # (K, B, D + 1, N) each: rows [:D] pair with P (resp. R), row D with alpha (resp. gamma)
    gk = g1[..., None, None]
    left = gk * beta_a[:, None, None, :] * uv[:, :, : d + 1]
    right = gk * beta_b[:, None, None, :] * uv[:, :, f : f + d + 1]
    if g2 is not None:
        s2 = g2[..., None, None]  # (E, B, 1, 1)
        left[:e] += s2 * uvw[:, :, : d + 1]
        right[:e] += s2 * uvw[:, :, f : f + d + 1]
    return left.mT, right.mT


def _forward_torch(p: Tensor, r: Tensor, beta_a: Tensor, beta_b: Tensor, inv_kernel: Tensor | None, e: int,
                   need_grad: bool, symmetric_diagonal: bool) -> tuple[Tensor, Tensor, Tensor | None, Tensor | None]:
    """The forward in torch operations, a block of pairs at a time: ``(out1 (K, B), out2 (E, B), uv, uvw)``.

    ``uv: (K, B, 2 f, N)`` and ``uvw: (E, B, 2 f, N)`` are the backward's products (None unless ``need_grad``,
    ``uvw`` also None without ``inv_kernel``), transposed (columns along the last axis), rows ``D + 1 .. f - 1``
    of each half zero:

    * per pair          ``uv  = [[beta_b R, beta_b]^T Q^T ; [beta_a P, beta_a]^T Q]``
    * per diagonal pair ``uvw = [[R, 1]^T (Q * W)^T ; [P, 1]^T (Q * W)]``
    """
    k_pairs, bsz, n, d1 = p.shape
    d = d1 - 1
    f = _padded(d + 1)
    out1 = p.new_zeros(k_pairs, bsz)
    out2 = p.new_zeros(e, bsz)
    uv = p.new_empty(k_pairs, bsz, 2 * f, n) if need_grad else None
    uvw = p.new_empty(e, bsz, 2 * f, n) if need_grad and inv_kernel is not None else None
    groups = _groups(k_pairs, e, bsz * n * n * p.element_size())
    # one workspace for every block's Q: a fresh multi-MB tensor per block costs page faults
    # (first-touch of newly mapped memory) comparable to the block's GEMM
    work = p.new_empty(max(k1 - k0 for k0, k1, _ in groups), bsz, n, n)
    for k0, k1, diag in groups:
        pk, rk = p[k0:k1], r[k0:k1]
        ones = pk.new_ones(pk.shape[:-1] + (1,))
        zeros = pk.new_zeros(pk.shape[:-1] + (f - d - 1,))
        zk = pk.new_zeros(pk.shape[:-1] + (_padded(d + 2) - d - 2,))
        ba, bb = beta_a[k0:k1, None, :], beta_b[k0:k1, None, :]  # (G, 1, N)
        r_aug = torch.cat([rk[..., :d], ones, rk[..., d:], zk], -1)  # [R, 1, gamma, 0]
        q = torch.matmul(torch.cat([pk, ones, zk], -1) * LOG2E, r_aug.mT, out=work[: k1 - k0]).exp2_()
        with_w = inv_kernel is not None and diag
        if not need_grad:
            # row-vector form (x^T Q^T rather than Q x): the fast GEMM shape, see ExpPairContract
            qb = torch.matmul(bb[:, :, None, :], q.mT)[..., 0, :]  # (G, B, N) = (Q beta_b)^T
            out1[k0:k1] = (qb * ba).sum(-1)
            if with_w:
                w_rows = inv_kernel[k0:k1].reshape(k1 - k0, 1, n * n)
                out2[k0:k1] = torch.matmul(w_rows, q.view(k1 - k0, bsz, n * n).mT)[:, 0]
            continue
        r1 = torch.cat([rk[..., :d], ones, zeros], -1)  # [R, 1, 0]
        p1 = torch.cat([pk[..., :d], ones, zeros], -1)  # [P, 1, 0]
        sym = diag and symmetric_diagonal
        prods = _left_products(q, bb[..., None] * r1, ba[..., None] * p1, sym)
        uv[k0:k1] = prods
        out1[k0:k1] = (prods[..., d, :] * ba).sum(-1)
        if with_w:
            q.mul_(inv_kernel[k0:k1, None])
            prods_w = _left_products(q, r1, p1, sym)
            uvw[k0:k1] = prods_w
            out2[k0:k1] = prods_w[..., d, :].sum(-1)
    return out1, out2, uv, uvw


def _padded(columns: int) -> int:
    """``columns`` rounded up to a multiple of 4: MKL's float64 GEMMs with 7 or 11 rows run at about half the
    rate of those with 8 or 12 (timed in-process on this project's machine), so the kernel pads its
    factors with zero columns."""
    return -(-columns // 4) * 4


def _left_products(q: Tensor, x_right: Tensor, x_left: Tensor, symmetric: bool) -> Tensor:
    """``[x_right^T Q^T ; x_left^T Q]`` for ``q: (..., N, N)``, ``x_*: (..., N, F)`` -> ``(..., 2 F, N)``.

    With ``symmetric`` (``Q = Q^T``) both blocks come from one GEMM.
    """
    if symmetric:
        return torch.matmul(torch.cat([x_right, x_left], -1).mT, q.mT)
    return torch.cat([torch.matmul(x_right.mT, q.mT), torch.matmul(x_left.mT, q)], -2)


def _inv_kernel_grad(p: Tensor, r: Tensor, g2: Tensor, shape: torch.Size) -> Tensor:
    """``sum_batch g2[a] * Q_aa`` for every output ``a``, recomputing ``Q_aa`` one at a time."""
    gw = p.new_zeros(shape)
    d = p.shape[-1] - 1
    for a in range(shape[0]):
        q = torch.exp2((p[a, ..., :d] * LOG2E) @ r[a, ..., :d].mT + LOG2E * (p[a, ..., d:] + r[a, ..., d:].mT))
        gw[a] = (g2[a][:, None, None] * q).sum(0)
    return gw


def contract(p: Tensor, r: Tensor, beta_a: Tensor, beta_b: Tensor, inv_kernel: Tensor | None, e: int,
             symmetric_diagonal: bool = False) -> tuple[Tensor, Tensor]:
    """Memory-lean ``(out1, out2)`` through :class:`ExpPairContract` (see the module docstring)."""
    tensors = (p, r, beta_a, beta_b) + ((inv_kernel,) if inv_kernel is not None else ())
    need_grad = torch.is_grad_enabled() and any(t.requires_grad for t in tensors)
    return ExpPairContract.apply(p, r, beta_a, beta_b, inv_kernel, e, need_grad, symmetric_diagonal)


def contract_autograd(p: Tensor, r: Tensor, beta_a: Tensor, beta_b: Tensor, inv_kernel: Tensor | None, e: int,
                      symmetric_diagonal: bool = False) -> tuple[Tensor, Tensor]:
    """The same ``(out1, out2)`` with plain differentiable torch operations (reference/baseline)."""
    d = p.shape[-1] - 1
    q = torch.exp(p[..., :d] @ r[..., :d].mT + p[..., d:] + r[..., d:].mT)  # (K, B, N, N)
    out1 = ((q @ beta_b[:, None, :, None])[..., 0] * beta_a[:, None, :]).sum(-1)
    if inv_kernel is None:
        return out1, p.new_zeros(e, p.shape[1])
    return out1, (q[:e] * inv_kernel[:, None]).sum((-2, -1))
