"""Gaussian-process dynamics model: one SE-ARD GP per output, full or sparse, in GPyTorch.

:class:`GPModel` learns ``N`` input-output pairs ``X (N, D) -> Y (N, E)`` with ``E`` independent GPs
(one GPyTorch ``ExactGP`` with ``batch_shape=(E,)``: zero mean, ``ScaleKernel(RBFKernel(ard))``,
``GaussianLikelihood``), float64. Hyperparameters maximise the exact marginal likelihood with
``torch.optim.LBFGS`` (strong Wolfe), warm-started from the previous fit.

Above ``sparse_threshold`` points it switches to SGPR (Titsias' variational sparse GP, GPyTorch's
``InducingPointKernel``) with ``num_inducing`` inducing inputs per output, optimised jointly with the
hyperparameters; propagation then costs ``O(M^2)`` per step, not ``O(N^2)``.

Moment matching needs only plain tensors; :meth:`GPModel.factors` supplies them (support points,
``beta``, the matrix ``W`` of the predictive variance ``s^2 - k^T W k``, lengthscales, signal and
noise variances), in the data's own units, cached until the data or the hyperparameters change.

Healthy hyperparameters
-----------------------
Bad hyperparameters silently ruin policy search, so the fit adds the original PILCO's curb
(``hypCurb.m``) to the negative log marginal likelihood:

``sum(((log l - log std(X)) / log(lengthscale_ratio)) ** 30) + sum(((log s - log n) / log(snr_max)) ** 30)``

It is negligible while every lengthscale lies within a factor ``lengthscale_ratio`` (100) of the
spread of its input and the signal-to-noise ratio ``s / n`` stays below ``snr_max`` (500), and grows
steeply outside, keeping the kernel matrices well conditioned without hard constraints. The noise
variance is additionally bounded below by ``noise_floor`` (1e-8): GPyTorch's default of 1e-4 is too
high for nearly noise-free simulated transitions.
"""

from __future__ import annotations

import math
import warnings
from contextlib import ExitStack
from dataclasses import dataclass

import gpytorch
import torch
from gpytorch.constraints import GreaterThan
from linear_operator.utils.errors import NanError, NotPSDError

from spmt_rl._checks import real
from spmt_rl.moments import GPFactors
from spmt_rl.moments.gp import _se_kernel
from spmt_rl.optim import minimize_lbfgs

__all__ = ["FitResult", "GPModel", "robust_cholesky"]

_DTYPE = torch.float64


class _BatchGP(gpytorch.models.ExactGP):
    """``E`` independent GPs as one batched ExactGP; sparse when ``inducing`` (M, D) is given.

    The sparse model's inducing inputs are shared by all outputs (as in PILCO's FITC), so the
    moment matching sees one support set of size ``M``.
    """

    def __init__(self, X, Y, likelihood, inducing=None):
        super().__init__(X, Y.T.contiguous(), likelihood)
        E, D = Y.shape[1], X.shape[1]
        batch = torch.Size([E])
        self.mean_module = gpytorch.means.ZeroMean(batch_shape=batch)
        base = gpytorch.kernels.ScaleKernel(
            gpytorch.kernels.RBFKernel(ard_num_dims=D, batch_shape=batch), batch_shape=batch
        )
        if inducing is None:
            self.covar_module = base
        else:
            self.covar_module = gpytorch.kernels.InducingPointKernel(base, inducing, likelihood)
        self.base_kernel = base

    def forward(self, x):
        return gpytorch.distributions.MultivariateNormal(self.mean_module(x), self.covar_module(x))


@dataclass(frozen=True)
class FitResult:
    """Outcome of :meth:`GPModel.fit`.

    Attributes:
        nll: final negative log marginal likelihood per data point, summed over outputs (without the curb).
        penalty: the hyperparameter curb at the optimum (per data point).
        iterations: L-BFGS iterations taken.
        sparse: whether the sparse (SGPR) model was used.
        num_data: ``N``.
    """

    nll: float
    penalty: float
    iterations: int
    sparse: bool
    num_data: int


def robust_cholesky(A: torch.Tensor, *, name: str = "matrix", max_tries: int = 6) -> torch.Tensor:
    """Cholesky factor of SPD matrices `(..., N, N)`, retrying with escalating jitter.

    Jitter starts at 1e-10 times the mean diagonal and grows 10x per try; a retry warns
    (``RuntimeWarning``), running out of tries raises ``NotPSDError``. Never returns NaN.
    """
    L, info = torch.linalg.cholesky_ex(A)
    if not bool((info > 0).any()):
        return L
    scale = A.diagonal(dim1=-2, dim2=-1).mean(-1, keepdim=True).clamp_min(1e-300)
    eye = torch.eye(A.shape[-1], dtype=A.dtype, device=A.device)
    for k in range(max_tries):
        jitter = scale * 10.0 ** (-10 + k)
        L, info = torch.linalg.cholesky_ex(A + jitter.unsqueeze(-1) * eye)
        if not bool((info > 0).any()):
            warnings.warn(
                f"Cholesky of {name} needed jitter {jitter.max().item():.1e} to succeed",
                RuntimeWarning,
                stacklevel=2,
            )
            return L
    raise NotPSDError(f"Cholesky of {name} failed even with jitter {jitter.max().item():.1e}")


def _check_data(X, Y, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    X = torch.as_tensor(X, dtype=_DTYPE, device=device)
    Y = torch.as_tensor(Y, dtype=_DTYPE, device=device)
    if X.ndim != 2 or Y.ndim != 2 or X.shape[0] != Y.shape[0]:
        raise ValueError(f"need inputs (N, D) and targets (N, E); got {tuple(X.shape)} and {tuple(Y.shape)}")
    if X.shape[0] < 2:
        raise ValueError(f"need at least 2 data points, got {X.shape[0]}")
    for name, T in (("inputs", X), ("targets", Y)):
        bad = (~torch.isfinite(T)).any(dim=1).nonzero().flatten()
        if bad.numel():
            rows = bad[:10].tolist()
            more = f" (and {bad.numel() - 10} more)" if bad.numel() > 10 else ""
            raise ValueError(f"{name} contain NaN/inf in rows {rows}{more}")
    return X, Y


class GPModel:
    """``E`` independent SE-ARD Gaussian processes (full or sparse) with a PILCO-style fit.

    Args:
        input_dim: ``D``.
        output_dim: ``E``.
        sparse_threshold: use the sparse model when ``N`` exceeds this (default 300).
        num_inducing: ``M``, inducing inputs of the sparse model (default 300).
        max_iter: L-BFGS iterations per fit.
        snr_max: signal-to-noise ratio ``s / n`` beyond which the curb bites.
        lengthscale_ratio: how far (as a factor) lengthscales may stray from the inputs' spread.
        noise_floor: lower bound of the noise variances.
        generator: random source for choosing the initial inducing inputs (a seeded ``torch.Generator`` on
            ``device``; default: one seeded with 0).
        device: where the data, the hyperparameters and the factors live (default: the CPU).
        inducing_jitter: added to the diagonal of the sparse model's inducing-point kernel matrix ``K_mm``
            when the factors are formed, relative to that diagonal's mean (default 0: none beyond what its
            Cholesky needs, see :func:`robust_cholesky`). See :attr:`inducing_jitter`.
    """

    def __init__(
        self,
        input_dim: int,
        output_dim: int,
        *,
        sparse_threshold: int = 300,
        num_inducing: int = 300,
        max_iter: int = 100,
        snr_max: float = 500.0,
        lengthscale_ratio: float = 100.0,
        noise_floor: float = 1e-8,
        generator: torch.Generator | None = None,
        device: torch.device | str | None = None,
        inducing_jitter: float = 0.0,
    ):
        if input_dim < 1 or output_dim < 1:
            raise ValueError(f"input_dim and output_dim must be >= 1, got {input_dim}, {output_dim}")
        if num_inducing < 1 or sparse_threshold < 1:
            raise ValueError("num_inducing and sparse_threshold must be >= 1")
        if not (snr_max > 1 and lengthscale_ratio > 1 and noise_floor > 0):
            raise ValueError("need snr_max > 1, lengthscale_ratio > 1 and noise_floor > 0")
        self.input_dim, self.output_dim = int(input_dim), int(output_dim)
        self.sparse_threshold, self.num_inducing = int(sparse_threshold), int(num_inducing)
        self.max_iter = int(max_iter)
        self.snr_max, self.lengthscale_ratio, self.noise_floor = snr_max, lengthscale_ratio, noise_floor
        self.device = torch.device("cpu" if device is None else device)
        self.generator = generator if generator is not None else torch.Generator(self.device).manual_seed(0)
        if self.generator.device.type != self.device.type:
            raise ValueError(f"the generator is on {self.generator.device}, the model on {self.device}")
        self._model: _BatchGP | None = None
        self._factors: GPFactors | None = None
        self._input_std: torch.Tensor | None = None
        self.inducing_jitter = inducing_jitter

    @property
    def inducing_jitter(self) -> float:
        """Relative jitter on the sparse model's ``K_mm`` in :meth:`factors` (the fit is unaffected).

        With many inducing inputs and long lengthscales ``K_mm`` is singular to machine precision, and ``W =
        K_mm^{-1} - Sigma`` then has entries of 1e6 to 1e11: the predictive variances cancel so badly that
        propagated state covariances can turn indefinite, and moment matching fails. A small relative jitter
        (1e-8) bounds ``W`` and reduces that cancellation; it is a remedy, not a guarantee. Setting it drops
        the cached factors.
        """
        return self._inducing_jitter

    @inducing_jitter.setter
    def inducing_jitter(self, value: float) -> None:
        self._inducing_jitter = float(real("inducing_jitter", value, "a number in [0, 1)", lambda v: 0 <= v < 1))
        self._factors = None

    # ----------------------------------------------------------------- data and fit
    @property
    def num_data(self) -> int:
        return 0 if self._model is None else self._model.train_inputs[0].shape[0]

    @property
    def is_sparse(self) -> bool:
        return self._model is not None and isinstance(
            self._model.covar_module, gpytorch.kernels.InducingPointKernel
        )

    @property
    def train_inputs(self) -> torch.Tensor:
        self._require_data()
        return self._model.train_inputs[0]

    @property
    def train_targets(self) -> torch.Tensor:
        """`(N, E)`."""
        self._require_data()
        return self._model.train_targets.T

    def set_data(self, X, Y) -> None:
        """Replace the training data, keeping the current hyperparameters (warm start).

        Args:
            X: `(N, D)` inputs (any device or array; moved to the model's device).
            Y: `(N, E)` targets.

        Raises:
            ValueError: wrong shapes or NaN/inf (naming the offending rows).
        """
        X, Y = _check_data(X, Y, self.device)
        if X.shape[1] != self.input_dim or Y.shape[1] != self.output_dim:
            raise ValueError(
                f"expected inputs (N, {self.input_dim}) and targets (N, {self.output_dim}), "
                f"got {tuple(X.shape)} and {tuple(Y.shape)}"
            )
        old = self._model
        sparse = X.shape[0] > self.sparse_threshold
        likelihood = gpytorch.likelihoods.GaussianLikelihood(
            batch_shape=torch.Size([self.output_dim]), noise_constraint=GreaterThan(self.noise_floor)
        ).to(dtype=_DTYPE, device=self.device)
        inducing = self._initial_inducing(X, old) if sparse else None
        model = _BatchGP(X, Y, likelihood, inducing).to(dtype=_DTYPE, device=self.device)
        if old is None:
            self._init_hypers(model, X, Y)
        else:
            self._copy_hypers(old, model)
        self._model = model
        self._input_std = X.std(0).clamp_min(1e-6)
        self._factors = None

    def _initial_inducing(self, X, old):
        M = min(self.num_inducing, X.shape[0])
        if old is not None and isinstance(old.covar_module, gpytorch.kernels.InducingPointKernel):
            prev = old.covar_module.inducing_points.detach()
            if prev.shape[-2] == M:
                return prev.clone()
        idx = torch.randperm(X.shape[0], generator=self.generator, device=self.device)[:M]
        return X[idx].clone()

    def _init_hypers(self, model, X, Y):
        """PILCO's initialisation: lengthscales = input spread, s = target std, n = s / 10."""
        ystd = Y.std(0).clamp_min(1e-4)
        model.base_kernel.base_kernel.lengthscale = X.std(0).clamp_min(1e-3).expand(self.output_dim, 1, -1)
        model.base_kernel.outputscale = ystd**2
        model.likelihood.noise = (ystd**2 / 100).clamp_min(2 * self.noise_floor).unsqueeze(-1)

    @staticmethod
    def _copy_hypers(old, new):
        o, n = old.base_kernel, new.base_kernel
        with torch.no_grad():
            n.base_kernel.raw_lengthscale.copy_(o.base_kernel.raw_lengthscale)
            n.raw_outputscale.copy_(o.raw_outputscale)
            new.likelihood.noise_covar.raw_noise.copy_(old.likelihood.noise_covar.raw_noise)

    def _require_data(self):
        if self._model is None:
            raise RuntimeError("GPModel has no data: call set_data(X, Y) or fit(X, Y) first")

    @staticmethod
    def _settings() -> ExitStack:
        """Exact linear algebra at every size we use: never CG/Lanczos, no fast predictive variances."""
        stack = ExitStack()
        stack.enter_context(gpytorch.settings.max_cholesky_size(10**7))
        stack.enter_context(gpytorch.settings.fast_computations(False, False, False))
        stack.enter_context(gpytorch.settings.fast_pred_var(False))
        return stack

    def penalty(self) -> torch.Tensor:
        """The hyperparameter curb (see the module docstring), a differentiable scalar."""
        self._require_data()
        k = self._model.base_kernel
        log_l = k.base_kernel.lengthscale.squeeze(-2).log()  # (E, D)
        log_snr = 0.5 * (k.outputscale.log() - self._model.likelihood.noise.squeeze(-1).log())
        ls = ((log_l - self._input_std.log()) / math.log(self.lengthscale_ratio)) ** 30
        snr = (log_snr / math.log(self.snr_max)) ** 30
        return ls.sum() + snr.sum()

    def _nll(self) -> torch.Tensor:
        """Negative log marginal likelihood (SGPR: minus its lower bound), summed over outputs, per point."""
        model = self._model
        mll = gpytorch.mlls.ExactMarginalLogLikelihood(model.likelihood, model)
        out = model(*model.train_inputs)
        return -mll(out, model.train_targets).sum()

    def fit(self, X=None, Y=None, *, max_iter: int | None = None) -> FitResult:
        """Maximise the marginal likelihood (plus curb) over the hyperparameters with L-BFGS.

        Args:
            X, Y: new data `(N, D)`, `(N, E)` (optional: refit on the current data).
            max_iter: L-BFGS iterations (default: the model's ``max_iter``).

        A non-finite loss or a failed Cholesky ends the search with a warning and the best
        hyperparameters seen restored (:func:`spmt_rl.optim.minimize_lbfgs`).
        """
        if X is not None or Y is not None:
            if X is None or Y is None:
                raise ValueError("pass both X and Y, or neither")
            self.set_data(X, Y)
        self._require_data()
        model = self._model
        model.train()
        params = [p for p in model.parameters() if p.requires_grad]
        n = self.num_data
        with self._settings():
            res = minimize_lbfgs(
                params, lambda: self._nll() + self.penalty() / n, max_iter=max_iter or self.max_iter,
                tolerance_grad=1e-7, tolerance_change=1e-10, catch=(NotPSDError, NanError),
                catch_reason="Cholesky failed", name="GP fit",
            )  # fmt: skip
            with torch.no_grad():
                nll = self._nll().item()
                pen = (self.penalty() / n).item()
        model.eval()
        self._factors = None
        return FitResult(nll=nll, penalty=pen, iterations=res.iterations, sparse=self.is_sparse, num_data=n)

    # ----------------------------------------------------------------- hyperparameters
    @property
    def lengthscales(self) -> torch.Tensor:
        """`(E, D)` lengthscales ``l`` (not squared)."""
        self._require_data()
        return self._model.base_kernel.base_kernel.lengthscale.detach().squeeze(-2)

    @property
    def signal_var(self) -> torch.Tensor:
        """`(E,)` signal variances ``s^2``."""
        self._require_data()
        return self._model.base_kernel.outputscale.detach()

    @property
    def noise_var(self) -> torch.Tensor:
        """`(E,)` noise variances ``n^2``."""
        self._require_data()
        return self._model.likelihood.noise.detach().squeeze(-1)

    # ----------------------------------------------------------------- what propagation needs
    def factors(self) -> GPFactors:
        """Plain-tensor factors for :func:`spmt_rl.moments.gp_moments_from_factors`, cached.

        Full GP: support = training inputs `(N, D)`, ``beta = (K + n^2 I)^{-1} y`` `(E, N)`,
        ``W = (K + n^2 I)^{-1}`` `(E, N, N)`. Sparse (SGPR, with ``Sigma = (K_mm + n^-2 K_mn K_nm)^{-1}``):
        support = the shared inducing inputs `(M, D)`, ``beta = n^-2 Sigma K_mn y`` `(E, M)`,
        ``W = K_mm^{-1} - Sigma`` `(E, M, M)`. The cache is dropped by :meth:`set_data`, :meth:`fit`
        and :meth:`load_state_dict`.
        """
        self._require_data()
        if self._factors is None:
            with torch.no_grad():
                self._factors = self._sparse_factors() if self.is_sparse else self._exact_factors()
        return self._factors

    def _exact_factors(self) -> GPFactors:
        X, Y = self.train_inputs, self.train_targets
        ell, sf2, sn2 = self.lengthscales, self.signal_var, self.noise_var
        eye = torch.eye(X.shape[0], dtype=_DTYPE, device=self.device)
        K = _se_kernel(X, X, ell, sf2) + sn2[:, None, None] * eye
        L = robust_cholesky(K, name="the GP kernel matrix")
        beta = torch.cholesky_solve(Y.T.unsqueeze(-1), L).squeeze(-1)
        W = torch.cholesky_inverse(L)
        return GPFactors(X, beta, ell, sf2, 0.5 * (W + W.transpose(-1, -2)))

    def _sparse_factors(self) -> GPFactors:
        """SGPR factors in the stable form of Titsias (2009) / GPflow's SGPR.

        With ``K_mm = L L^T``, ``V = L^{-1} K_mn / n`` and ``B = I + V V^T = L_B L_B^T``:
        ``Sigma = L^{-T} B^{-1} L^{-1}``, ``beta = L^{-T} B^{-1} V y / n`` and
        ``W = K_mm^{-1} - Sigma = L^{-T} (I - B^{-1}) L^{-1}``; no matrix is formed whose condition
        number scales with ``1 / n^2``. ``K_mm`` here carries :attr:`inducing_jitter`.
        """
        X, Y = self.train_inputs, self.train_targets
        Z = self._model.covar_module.inducing_points.detach()  # (M, D), shared by the outputs
        ell, sf2, sn2 = self.lengthscales, self.signal_var, self.noise_var
        M = Z.shape[-2]
        eye = torch.eye(M, dtype=_DTYPE, device=self.device)
        Kmm = _se_kernel(Z, Z, ell, sf2)
        if self.inducing_jitter > 0:
            Kmm = Kmm + (self.inducing_jitter * Kmm.diagonal(dim1=-2, dim2=-1).mean(-1))[:, None, None] * eye
        Kmn = _se_kernel(Z, X, ell, sf2)
        L = robust_cholesky(Kmm, name="the inducing-point kernel matrix")
        V = torch.linalg.solve_triangular(L, Kmn, upper=False) / sn2.sqrt()[:, None, None]
        LB = robust_cholesky(eye + V @ V.transpose(-1, -2), name="the SGPR posterior precision")
        Binv = torch.cholesky_inverse(LB)
        Vy = (V @ Y.T.unsqueeze(-1)) / sn2.sqrt()[:, None, None]  # (E, M, 1)
        Linv = torch.linalg.solve_triangular(L, eye.expand_as(Kmm), upper=False)  # L^{-1}
        beta = (Linv.transpose(-1, -2) @ (Binv @ Vy)).squeeze(-1)
        W = Linv.transpose(-1, -2) @ (eye - Binv) @ Linv
        return GPFactors(Z, beta, ell, sf2, 0.5 * (W + W.transpose(-1, -2)))

    def predict(self, X) -> tuple[torch.Tensor, torch.Tensor]:
        """Latent posterior mean and variance at test inputs, each `(N*, E)`, from :meth:`factors`.

        This is exactly what moment matching reduces to at a deterministic input. For the full GP it
        equals GPyTorch's posterior (tested); for the sparse GP it is SGPR's (DTC) predictive, which
        GPyTorch's own eval-mode posterior is not: with ``sgpr_diagonal_correction`` on (its default)
        GPyTorch also corrects the *training* covariance's diagonal, a FITC-like predictor that
        differs from the bound the hyperparameters were fitted to.
        """
        F = self.factors()
        X = torch.as_tensor(X, dtype=_DTYPE, device=self.device)
        if X.ndim != 2 or X.shape[1] != self.input_dim:
            raise ValueError(f"X must be (N*, {self.input_dim}), got {tuple(X.shape)}")
        k = _se_kernel(F.support, X, F.lengthscales, F.signal_var)  # (E, N, N*)
        mean = (F.beta.unsqueeze(-2) @ k).squeeze(-2)
        var = F.signal_var[:, None] - (k * (F.inv_kernel @ k)).sum(-2)
        return mean.T, var.T.clamp_min(0)

    def gpytorch_posterior(self, X) -> tuple[torch.Tensor, torch.Tensor]:
        """GPyTorch's own eval-mode latent posterior mean and variance `(N*, E)` (for checking)."""
        self._require_data()
        X = torch.as_tensor(X, dtype=_DTYPE, device=self.device)
        self._model.eval()
        with self._settings(), torch.no_grad():
            post = self._model(X)
        return post.mean.T, post.variance.T

    # ----------------------------------------------------------------- persistence
    def state_dict(self) -> dict:
        """Data, hyperparameters, (sparse) inducing inputs and :attr:`inducing_jitter`, as plain tensors."""
        self._require_data()
        return {
            "inputs": self.train_inputs.clone(),
            "targets": self.train_targets.clone(),
            "model": {k: v.detach().clone() for k, v in self._model.state_dict().items()},
            "inducing_jitter": torch.tensor(self.inducing_jitter, dtype=_DTYPE),
        }

    def load_state_dict(self, state: dict) -> None:
        """Restore :meth:`state_dict` (one without ``inducing_jitter`` restores 0)."""
        jitter = state.get("inducing_jitter")
        self.set_data(state["inputs"], state["targets"])
        self._model.load_state_dict(state["model"])
        self._model.eval()
        self.inducing_jitter = 0.0 if jitter is None else float(jitter)

