"""The exact GP marginal likelihood with analytic gradients, and its L-BFGS-B fit.

Everything is in the normalised space of :mod:`ddscbf_gp.learners.gp` (inputs in the unit cube,
standardised targets). Hyper-parameters are optimised as ``θ = (log ℓ (n), log s², c, log σ²_add)``
(``c`` only for the constant mean, ``σ²_add`` only when the additional noise is learned) under the same
bounds as the gpytorch path (lengthscales in :data:`LENGTHSCALE_BOUNDS`, ``σ²_add ≥`` the noise floor).

The loss is gpytorch's ``ExactMarginalLogLikelihood`` negated and divided by N::

    L(θ) = [½ rᵀ K̃⁻¹ r + ½ log|K̃| + (N/2) log 2π] / N,    r = y − c,  K̃ = K + diag(noise) + σ²_add I

with one Cholesky ``K̃ = LLᵀ`` per evaluation (an explicit basis adds the fixed ``b ΦΦᵀ`` to K̃, handled by
Woodbury through a p × p matrix so that only the stationary part is factorised; it has no parameter, so every
derivative below keeps K = the stationary part); ``α = K̃⁻¹ r`` and ``W = ααᵀ − K̃⁻¹`` give every partial
derivative as a trace, ``∂L/∂θ_k = −½ tr(W ∂K̃/∂θ_k)/N`` (and ``∂L/∂c = −1ᵀα/N``):
``∂K/∂log ℓ_d = K ∘ D_d`` (RBF) or ``s²(5/3)(1 + √5 q)e^{−√5 q} ∘ D_d`` (Matérn-5/2) with
``D_d = (Δz_d/ℓ_d)²``, ``∂K/∂log s² = K``, ``∂K̃/∂log σ²_add = σ²_add I``.

Convergence (reported for every optimiser, :func:`convergence`): the relative change of the loss over
the last iteration ``|L_k − L_{k−1}|/max(1, |L_k|) ≤ ftol`` **and** the projected gradient
``‖∇L‖_∞ ≤ gtol`` (components at an active bound pointing outward are zero), or the projected gradient
alone below ``gtol/100``; for L-BFGS also a projected gradient ``≤ gtol`` where the line search finds no
further decrease (a stationary point to rounding).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

_SQRT5 = math.sqrt(5.0)
#: Default tolerances of the convergence criterion (per-point loss, log-parameters).
FTOL, GTOL = 1e-9, 1e-4
#: Bounds of log s² (outputscale of standardised targets) and of log σ²_add from above.
LOG_OUTPUTSCALE_BOUNDS = (math.log(1e-6), math.log(1e4))
LOG_ADD_NOISE_MAX = math.log(1e2)


@dataclass(frozen=True)
class Layout:
    """Where each hyper-parameter sits in θ, and θ's box bounds."""

    n: int
    constant: bool
    learn_noise: bool
    ls_bounds: tuple[float, float]
    noise_floor: float

    @property
    def size(self) -> int:
        return self.n + 1 + int(self.constant) + int(self.learn_noise)

    def bounds(self) -> list[tuple[float | None, float | None]]:
        lo, hi = math.log(self.ls_bounds[0]), math.log(self.ls_bounds[1])
        b: list[tuple[float | None, float | None]] = [(lo, hi)] * self.n + [LOG_OUTPUTSCALE_BOUNDS]
        if self.constant:
            b.append((None, None))
        if self.learn_noise:
            b.append((math.log(self.noise_floor), LOG_ADD_NOISE_MAX))
        return b

    def pack(self, ls: Tensor, outputscale: float, constant: float, add_noise: float) -> np.ndarray:
        th = [*torch.as_tensor(ls, dtype=torch.float64).log().tolist(), math.log(outputscale)]
        if self.constant:
            th.append(float(constant))
        if self.learn_noise:
            th.append(math.log(max(add_noise, self.noise_floor)))
        return self.clip(np.asarray(th, dtype=np.float64))

    def unpack(self, th: np.ndarray) -> tuple[Tensor, float, float, float]:
        """``(lengthscale (n,), outputscale, constant, additional noise)`` from θ."""
        ls = torch.from_numpy(np.exp(th[: self.n]).copy())
        os_ = float(math.exp(th[self.n]))
        i = self.n + 1
        const = float(th[i]) if self.constant else 0.0
        i += int(self.constant)
        add = float(math.exp(th[i])) if self.learn_noise else 0.0
        return ls, os_, const, add

    def clip(self, th: np.ndarray) -> np.ndarray:
        out = th.copy()
        for k, (lo, hi) in enumerate(self.bounds()):
            if lo is not None:
                out[k] = max(out[k], lo)
            if hi is not None:
                out[k] = min(out[k], hi)
        return out


class ExactMLL:
    """``L(θ)`` and ``∇L(θ)`` for fixed data ``Z (N, n)``, ``y (N,)`` and fixed noise variances ``noise (N,)``."""

    def __init__(
        self,
        kind: str,
        Z: Tensor,
        y: Tensor,
        noise: Tensor,
        layout: Layout,
        *,
        basis_phi: Tensor | None = None,
        basis_var: float = 0.0,
    ) -> None:
        self.kind, self.Z, self.y, self.noise, self.layout = kind, Z, y, noise, layout
        # an explicit basis: features Φ (N, p) with N(0, b) coefficients, i.e. K̃ = K_y + b ΦΦᵀ, or None
        self.phi, self.bvar = basis_phi, float(basis_var)
        self.N = Z.shape[0]
        # squared coordinate differences per dimension, flattened to (n, N²), computed once
        self.sq = torch.stack(
            [torch.square(Z[:, d : d + 1] - Z[:, d]).reshape(-1) for d in range(Z.shape[1])]
        )
        self.evaluations = 0
        self.cholesky_failures = 0

    def __call__(self, th: np.ndarray, *, grad: bool = True) -> tuple[float, np.ndarray | None]:
        self.evaluations += 1
        lay = self.layout
        ls, os_, const, add = lay.unpack(th)
        N = self.N
        inv_ls2 = 1.0 / torch.square(ls)
        q2 = (inv_ls2 @ self.sq).reshape(N, N)  # Σ_d D_d, D_d = (Δz_d/ℓ_d)²
        if self.kind == "rbf":
            K = torch.exp(q2.mul_(-0.5)).mul_(os_)
            dK_base = K  # ∂K/∂log ℓ_d = K ∘ D_d
        else:
            q = torch.sqrt(q2)
            e = torch.exp(-_SQRT5 * q)
            lin = q.mul_(_SQRT5).add_(1.0)  # 1 + √5 q
            K = (lin + (5.0 / 3.0) * q2) * e * os_
            dK_base = lin.mul_(e).mul_(os_ * 5.0 / 3.0)
        Kt = K.clone()
        Kt.diagonal().add_(self.noise + add)
        L, info = torch.linalg.cholesky_ex(Kt)
        if int(info) != 0:
            self.cholesky_failures += 1
            return math.inf, None
        r = (self.y - const).unsqueeze(-1)
        logdet = 2.0 * torch.log(L.diagonal()).sum()
        H = None
        if self.phi is None:
            alpha = torch.cholesky_solve(r, L).squeeze(-1)
        else:  # Woodbury with M = I/b + ΦᵀK_y⁻¹Φ: K̃⁻¹ = K_y⁻¹ − GM⁻¹Gᵀ (G = K_y⁻¹Φ), |K̃| = |K_y| bᵖ |M|
            B = torch.linalg.solve_triangular(L, self.phi, upper=False)
            Mm = B.T @ B
            Mm.diagonal().add_(1.0 / self.bvar)
            LM, info = torch.linalg.cholesky_ex(Mm)
            if int(info) != 0:
                self.cholesky_failures += 1
                return math.inf, None
            w = torch.cholesky_solve(B.T @ torch.linalg.solve_triangular(L, r, upper=False), LM)
            alpha = torch.cholesky_solve(r - self.phi @ w, L).squeeze(-1)
            logdet = logdet + self.phi.shape[1] * math.log(self.bvar) + 2.0 * torch.log(LM.diagonal()).sum()
            if grad:
                H = torch.linalg.solve_triangular(LM, torch.cholesky_solve(self.phi, L).T, upper=False)
        loss = (
            float(0.5 * (r.squeeze(-1) @ alpha) + 0.5 * logdet + 0.5 * self.N * math.log(2 * math.pi))
            / self.N
        )
        if not math.isfinite(loss):  # non-finite hyper-parameters or data
            self.cholesky_failures += 1
            return math.inf, None
        if not grad:
            return loss, None
        Kinv = torch.cholesky_inverse(L)
        if H is not None:
            Kinv = Kinv - H.T @ H  # K̃⁻¹ = K_y⁻¹ − GM⁻¹Gᵀ, GM⁻¹Gᵀ = HᵀH with H = L_M⁻¹Gᵀ
        W = Kinv.addr_(alpha, alpha, beta=-1.0)  # ααᵀ − K̃⁻¹
        trW = float(W.diagonal().sum())
        trWK = float((W * K).sum())
        M = W.mul_(dK_base).reshape(-1)  # W ∘ ∂K-base (W is not needed afterwards)
        g = (-0.5 / self.N * (self.sq @ M) * inv_ls2).tolist()  # ½ tr(W (∂K-base ∘ D_d)) per d
        g.append(-0.5 * trWK / self.N)
        if lay.constant:
            g.append(-float(alpha.sum()) / self.N)
        if lay.learn_noise:
            g.append(-0.5 * add * trW / self.N)
        return loss, np.asarray(g, dtype=np.float64)


def projected_gradient_norm(th: np.ndarray, g: np.ndarray, layout: Layout) -> float:
    """``‖∇L‖_∞`` with the components at an active bound that point out of the box set to 0."""
    pg = g.copy()
    for k, (lo, hi) in enumerate(layout.bounds()):
        if lo is not None and th[k] <= lo + 1e-10 and pg[k] > 0:
            pg[k] = 0.0
        if hi is not None and th[k] >= hi - 1e-10 and pg[k] < 0:
            pg[k] = 0.0
    return float(np.abs(pg).max()) if pg.size else 0.0


def convergence(
    loss_prev: float, loss: float, pgnorm: float, *, ftol: float = FTOL, gtol: float = GTOL
) -> bool:
    """The convergence criterion of the module docstring."""
    if not (math.isfinite(loss) and math.isfinite(pgnorm)):
        return False
    rel = abs(loss - loss_prev) / max(1.0, abs(loss)) if math.isfinite(loss_prev) else math.inf
    return (rel <= ftol and pgnorm <= gtol) or pgnorm <= gtol / 100.0


def _loss_noise(fun: ExactMLL, th: np.ndarray, loss: float, g: np.ndarray) -> float:
    """The rounding noise of ``fun`` at ``th``: the largest deviation from the linear model ``loss + g·ε`` over
    two steps ε of relative size 1e-9 (far below any change the gradient predicts there)."""
    noise = 0.0
    for sign in (1.0, -1.0):
        eps = sign * 1e-9 * (1.0 + np.abs(th))
        val, _ = fun(th + eps, grad=False)
        if not math.isfinite(val):
            return math.inf
        noise = max(noise, abs(val - loss - float(g @ eps)))
    return noise


def lbfgs(fun: ExactMLL, th0: np.ndarray, *, maxiter: int, ftol: float = FTOL, gtol: float = GTOL) -> dict:
    """Minimise ``fun`` from ``th0`` by scipy's L-BFGS-B (box bounds), stopping by :func:`convergence`.

    Returns ``{"theta", "loss", "iterations", "converged", "pgnorm", "message"}``.
    """
    from scipy.optimize import minimize

    lay = fun.layout
    cache: dict = {}

    def f(th):
        loss, g = fun(th)
        if not math.isfinite(loss):  # a non-PD K̃: a large value sends the line search back
            return 1e10, np.zeros_like(th)
        cache["last"] = (th.copy(), loss, g)
        cache.setdefault("start", loss)  # the loss at th0 (scipy evaluates it first)
        return loss, g

    trace: list[float] = []

    class _Stop(Exception):
        pass

    def callback(intermediate_result):
        trace.append(float(intermediate_result.fun))
        th_k = np.asarray(intermediate_result.x)
        last = cache.get("last")
        if last is None or not np.array_equal(last[0], th_k):
            return
        if len(trace) >= 2 and convergence(
            trace[-2], trace[-1], projected_gradient_norm(th_k, last[2], lay), ftol=ftol, gtol=gtol
        ):
            raise StopIteration

    res = minimize(
        f,
        lay.clip(th0),
        jac=True,
        method="L-BFGS-B",
        bounds=lay.bounds(),
        callback=callback,
        options={"maxiter": maxiter, "ftol": ftol * 1e-3, "gtol": gtol / 100.0, "maxcor": 20},
    )
    th = np.asarray(res.x, dtype=np.float64)
    last = cache.get("last")
    loss, g = (last[1], last[2]) if last is not None and np.array_equal(last[0], th) else fun(th)
    if g is None:
        return {
            "theta": th,
            "loss": math.inf,
            "iterations": int(res.nit),
            "converged": False,
            "pgnorm": math.inf,
            "message": "the final kernel matrix is not positive definite",
        }
    pg = projected_gradient_norm(th, g, lay)
    # the loss before the last iteration: with a single iteration (a warm start next to the optimum) that is
    # the loss at th0, so such a run can still be judged converged
    prev = trace[-2] if len(trace) >= 2 else (cache.get("start", math.inf) if len(trace) == 1 else math.inf)
    # the line search finding no decrease with a small gradient is a stationary point to rounding; so is one
    # where the last step's decrease is within the objective's own rounding noise at th (ill-conditioned K̃)
    stalled = "ABNORMAL" in str(res.message) and (
        pg <= gtol or (math.isfinite(prev) and prev - loss <= 10.0 * _loss_noise(fun, th, loss, g))
    )
    conv = convergence(prev, loss, pg, ftol=ftol, gtol=gtol) or stalled
    return {
        "theta": th,
        "loss": loss,
        "iterations": int(res.nit),
        "converged": bool(conv),
        "pgnorm": pg,
        "message": str(res.message),
    }
