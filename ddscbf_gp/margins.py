r"""Robustness margins σ + ε of Proposition 1: how much the learned Δ̂ = μ may be wrong on C.

Four kinds (DESIGN.md §3):

``paper``
    The decomposition of the paper's §III-B, ``σ = η + δ + 2θ`` (+ the user's ε):
    ``η = max_i |μ(x_i) − Δ̃_i|`` (optimisation error), ``δ = max_i (bias_i + √(2/π)·se_i)``
    (L1 estimation error: E|N(0, se²)| = √(2/π)·se, plus a deterministic bias bound),
    ``θ = L · h`` with ``h`` the fill distance of the training points over the grid of C and
    ``L = max(L_μ, L_Δ)`` (``L_μ`` = max ‖∇μ‖ over the grid by autograd; ``L_Δ`` the user's
    ``lipschitz_delta``, else the probabilistic Lipschitz constant of a GP sample (Lederer et al.
    2019, Thm 3.2, confidence 1 − δ) for a GP, else — for the MLP — ``L_μ`` itself, a stated
    heuristic). A global constant: ``pointwise(x) = σ + ε`` everywhere.
``lederer``
    Lederer, Umlauft & Hirche (NeurIPS 2019) Thm 3.1 for Δ a sample of the GP prior on the domain
    box X: with probability ≥ 1 − δ, for all x ∈ X,
    ``|Δ(x) − μ(x)| ≤ √β(τ)·s(x) + γ(τ)``, ``β(τ) = 2 log(M(τ)/δ₁)``,
    ``γ(τ) = τ(L_μ + L_Δ) + √β(τ)·ω(τ)``, ``L_μ ≤ L_k √N ‖K̃⁻¹(y − m)‖``,
    ``ω(τ) ≤ √(2τ L_k (1 + N ‖K̃⁻¹‖ max k))`` (the *inverse* ‖K̃⁻¹‖, not ‖K̃‖). δ is split by a
    union bound: δ₁ = δ/2 for Thm 3.1 and δ_L = δ/2 for the Lipschitz constant L_Δ of Thm 3.2.
    τ minimises ``√β(τ)·max_grid s + γ(τ)`` over 241 log-spaced values in [1e−24·r, 1e−2·r]
    (r = the longest edge of the domain box). ``pointwise(x) = √β s(x) + γ + ε``.
    Covering number: the regular grid with per-dimension spacing ``2τ/√n`` is a τ-cover in the
    Euclidean norm, so ``M(τ) = ∏_i ⌈w_i √n / (2τ)⌉`` (w_i the box widths) — the per-dimension
    product, which is ≤ (1 + r/τ)ⁿ of DESIGN.md for n ≤ 4 and valid for every n.
    Only for exact GP models.
``beta``
    ``β·s(x)`` (+ ε): a heuristic with no guarantee; ``heuristic=True``.
``none``
    ``0`` (+ ε).

Every margin is non-negative. The global value is the sup over the grid of C (Proposition 1's
constant); ``Margin.pointwise(x)`` gives m(x) for the relaxed safety condition.

Kernel constants (derivations; all in original input/target units, i.e. lengthscales ``ℓ_i`` =
normalised lengthscale × data width, signal variance ``s² = σ_y² × outputscale``; ``u = (x−x')/ℓ``
componentwise, ``q = ‖u‖``, ``ℓ_min = min_i ℓ_i``):

* Lipschitz constant of ``k(·, x')`` (``L_k``). ``∇_x k = κ'(q) ∇_x q`` with
  ``‖∇_x q‖ = ‖D⁻¹u‖/q ≤ 1/ℓ_min``.
  RBF, ``κ(q) = s² e^{−q²/2}``: ``|κ'| = s² q e^{−q²/2} ≤ s² e^{−1/2}`` (at q = 1), so
  ``L_k = s² e^{−1/2}/ℓ_min`` (tight along the shortest lengthscale).
  Matérn-5/2, ``κ(q) = s²(1 + √5q + 5q²/3)e^{−√5q}``: ``κ'(q) = −(5/3)s² q(1 + √5q)e^{−√5q}``,
  maximal where ``5q² − √5q − 1 = 0``, i.e. ``√5q = φ`` (the golden ratio), so
  ``L_k = (5/3)(φ/√5)(1 + φ)e^{−φ} s²/ℓ_min ≈ 0.6261 s²/ℓ_min``.
* Derivative kernels ``k^{∂i} = ∂²k/∂x_i∂x'_i`` (Thm 3.2).
  RBF: ``k^{∂i} = (s²/ℓ_i²)(1 − u_i²)e^{−q²/2}``, so ``k^{∂i}(x,x) = s²/ℓ_i²``. Its gradient in u
  has squared norm ``e^{−q²}[(1 − a²)²b² + a²(3 − a²)²]`` (a = u_i, b² = q² − a²) ≤
  ``e^{−1} + max_t t(3 − t)²e^{−t}`` (t* = 3 − √6), hence
  ``L^{∂i} = C_RBF s²/(ℓ_i² ℓ_min)``, ``C_RBF = √(e^{−1} + t*(3 − t*)²e^{−t*}) ≈ 1.508``.
  Matérn-5/2: ``k^{∂i} = (5s²/(3ℓ_i²))(1 + √5q − 5u_i²)e^{−√5q}``, ``k^{∂i}(x,x) = 5s²/(3ℓ_i²)``;
  the u-gradient is ``e^{−√5q}(−5u + 5√5 u_i² u/q − 10u_i e_i)`` with norm ≤
  ``(15q + 5√5q²)e^{−√5q}``, maximal at ``q* = (√65 − √5)/10``, hence
  ``L^{∂i} = (5/3)·C_M·s²/(ℓ_i² ℓ_min)``, ``C_M ≈ 3.407``. (Matérn-5/2 has only two continuous
  derivatives at 0, fewer than the four Thm 3.2 asks for; the theorem's proof uses only the
  Lipschitz continuity of k^{∂i} through the Dudley bound, which holds here — stated in the
  breakdown.)
* Thm 3.2: with probability ≥ 1 − δ_L a sample is Lipschitz with constant ``‖L̂‖₂``,
  ``L̂_i = √(2 log(2n/δ_L))·σ_i + 12√(6n)·max(σ_i, √(r_X L^{∂i}))``, ``σ_i = √(k^{∂i}(x,x))`` and
  ``r_X`` the diameter (maximal extension) of the domain box.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import torch
from torch import Tensor

from .box import Box
from .errors import ConfigError, ModelError, ShapeError

__all__ = [
    "MarginKind",
    "Margin",
    "compute_margin",
    "evaluate",
    "kernel_lipschitz",
    "derivative_kernel_constants",
    "gp_sample_lipschitz",
    "log_covering_number",
    "fill_distance",
    "max_grad_norm",
]

_PHI = (1.0 + math.sqrt(5.0)) / 2.0
_MATERN_LK = (5.0 / 3.0) * (_PHI / math.sqrt(5.0)) * (1.0 + _PHI) * math.exp(-_PHI)
_T_RBF = 3.0 - math.sqrt(6.0)
_C_RBF = math.sqrt(math.exp(-1.0) + _T_RBF * (3.0 - _T_RBF) ** 2 * math.exp(-_T_RBF))
_Q_M = (math.sqrt(65.0) - math.sqrt(5.0)) / 10.0
_C_MATERN = (15.0 * _Q_M + 5.0 * math.sqrt(5.0) * _Q_M**2) * math.exp(-math.sqrt(5.0) * _Q_M)
_TAU_GRID = 241


class MarginKind(enum.Enum):
    PAPER = "paper"
    LEDERER = "lederer"
    BETA = "beta"
    NONE = "none"


@dataclass(frozen=True, kw_only=True)
class Margin:
    """A margin m(x) = ``offset + sd_coefficient · s(x)`` (s the learner's posterior SD).

    ``global_value``: sup over the grid of C (Proposition 1's σ + ε). ``breakdown``: the components
    (see :func:`compute_margin`). ``heuristic``: True when no guarantee backs the value.
    """

    kind: MarginKind
    global_value: float
    breakdown: dict
    heuristic: bool
    offset: float = 0.0
    sd_coefficient: float = 0.0
    model: object = field(default=None, repr=False, compare=False)

    def __repr__(self) -> str:
        tag = ", heuristic" if self.heuristic else ""
        return (
            f"Margin(kind={self.kind.value!r}, global={self.global_value:.4g}, offset={self.offset:.4g}, "
            f"sd_coefficient={self.sd_coefficient:.4g}{tag})"
        )

    def pointwise(self, x: Tensor) -> Tensor:
        """m(x) ``(B,)`` at ``x (B, n)``; a constant for ``paper``/``none``."""
        if not isinstance(x, Tensor) or x.ndim != 2:
            shape = tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__
            raise ShapeError(f"x: got {shape}, expected (B, n)")
        n = getattr(self.model, "n", None)
        if n is not None and x.shape[1] != n:
            raise ShapeError(f"x: got shape {tuple(x.shape)}, expected (B, {n})")
        dt = x.dtype if x.is_floating_point() else torch.float64
        if self.sd_coefficient == 0.0:
            return torch.full((x.shape[0],), float(self.offset), dtype=dt, device=x.device)
        sd = self.model.predict(x).sd
        return (self.offset + self.sd_coefficient * sd).to(dt)

    def to_dict(self) -> dict:
        return {
            "kind": self.kind.value,
            "global_value": self.global_value,
            "heuristic": self.heuristic,
            "offset": self.offset,
            "sd_coefficient": self.sd_coefficient,
            "breakdown": _jsonable(self.breakdown),
        }


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, Tensor):
        return obj.detach().cpu().tolist()
    if isinstance(obj, float) and not math.isfinite(obj):
        return str(obj)
    return obj


# --------------------------------------------------------------------------------------------
# Kernel constants (see the module docstring for the derivations)
# --------------------------------------------------------------------------------------------


def _check_kernel(kind: str) -> None:
    if kind not in ("rbf", "matern52"):
        raise ConfigError(f"kernel: got {kind!r}; constants are derived for 'rbf' and 'matern52'")


def kernel_lipschitz(kind: str, lengthscale, outputscale: float) -> float:
    """``L_k``: Lipschitz constant of ``x ↦ k(x, x')`` for every ``x'`` (ARD, ``lengthscale (n,)``)."""
    _check_kernel(kind)
    lmin = float(torch.as_tensor(lengthscale, dtype=torch.float64).min())
    c = math.exp(-0.5) if kind == "rbf" else _MATERN_LK
    return c * float(outputscale) / lmin


def derivative_kernel_constants(kind: str, lengthscale, outputscale: float) -> tuple[Tensor, Tensor]:
    """``(σ_i, L^{∂i})`` ``(n,)`` each: ``σ_i = √(k^{∂i}(x,x))`` and the Lipschitz constant of ``k^{∂i}``."""
    _check_kernel(kind)
    ls = torch.as_tensor(lengthscale, dtype=torch.float64).reshape(-1)
    s2 = float(outputscale)
    if kind == "rbf":
        sd = math.sqrt(s2) / ls
        lip = _C_RBF * s2 / (ls**2 * ls.min())
    else:
        sd = math.sqrt(5.0 / 3.0 * s2) / ls
        lip = (5.0 / 3.0) * _C_MATERN * s2 / (ls**2 * ls.min())
    return sd, lip


def gp_sample_lipschitz(
    kind: str, lengthscale, outputscale: float, *, diameter: float, delta_L: float
) -> float:
    """Lederer et al. (2019) Thm 3.2: a Lipschitz constant of a GP sample on a set of the given
    ``diameter``, holding with probability ≥ 1 − ``delta_L``."""
    if not 0.0 < delta_L < 1.0:
        raise ConfigError(f"delta_L: got {delta_L}, need 0 < delta_L < 1")
    sd, lip = derivative_kernel_constants(kind, lengthscale, outputscale)
    n = sd.shape[0]
    per = math.sqrt(2.0 * math.log(2.0 * n / delta_L)) * sd + 12.0 * math.sqrt(6.0 * n) * torch.maximum(
        sd, torch.sqrt(diameter * lip)
    )
    return float(per.norm())


def log_covering_number(widths, tau: float) -> float:
    """``log M(τ)``, ``M(τ) = ∏_i max(1, ⌈w_i √n/(2τ)⌉)``: a Euclidean τ-cover of the box with widths ``w``."""
    w = [float(v) for v in widths]
    n = len(w)
    return sum(math.log(max(1.0, math.ceil(wi * math.sqrt(n) / (2.0 * tau)))) for wi in w)


def fill_distance(grid: Tensor, X: Tensor, *, chunk: int = 4096) -> float:
    """``max_g min_i ‖g − x_i‖`` over ``grid (G, n)`` and training points ``X (N, n)`` (chunked)."""
    best = 0.0
    for s in range(0, grid.shape[0], chunk):
        d = torch.cdist(grid[s : s + chunk], X, compute_mode="donot_use_mm_for_euclid_dist")
        best = max(best, float(d.min(dim=1).values.max()))
    return best


def max_grad_norm(model, grid: Tensor, *, chunk: int = 4096) -> float:
    """``max_g ‖∇μ(g)‖`` over ``grid (G, n)``, by autograd through ``model.mean``."""
    best = 0.0
    for s in range(0, grid.shape[0], chunk):
        x = grid[s : s + chunk].detach().to(torch.float64).clone().requires_grad_(True)
        with torch.enable_grad():
            mu = model.mean(x)
            (g,) = torch.autograd.grad(mu.sum(), x)
        best = max(best, float(g.norm(dim=1).max()))
    return best


# --------------------------------------------------------------------------------------------
# compute_margin / evaluate
# --------------------------------------------------------------------------------------------


def _is_gp(model) -> bool:
    from .learners.gp import GPModel, SparseGPModel

    return isinstance(model, (GPModel, SparseGPModel))


def _gp_lipschitz_delta(model, domain: Box, delta_L: float) -> tuple[float, dict]:
    hp = model.hyperparameters
    diam = math.sqrt(sum(w * w for w in domain.widths))
    L = gp_sample_lipschitz(
        model.kernel_name, hp["lengthscale"], hp["outputscale"], diameter=diam, delta_L=delta_L
    )
    return L, {"diameter": diam, "delta_L": delta_L}


def _as_points(t, n: int | None, name: str) -> Tensor:
    if t is None:
        raise ConfigError(f"{name}: required for this margin kind")
    t = torch.as_tensor(t).detach().to(torch.float64)
    if t.ndim != 2 or (n is not None and t.shape[1] != n) or t.shape[0] < 1:
        raise ShapeError(
            f"{name}: got shape {tuple(t.shape)}, expected (G, {n if n is not None else 'n'}) with G >= 1"
        )
    if not torch.isfinite(t).all():
        raise ConfigError(f"{name}: has non-finite entries")
    return t


def _as_vector(t, N: int, name: str) -> Tensor:
    t = torch.as_tensor(t).detach().to(torch.float64)
    if t.ndim != 1 or t.shape[0] != N:
        raise ShapeError(f"{name}: got shape {tuple(t.shape)}, expected ({N},)")
    if not torch.isfinite(t).all():
        raise ConfigError(f"{name}: has non-finite entries")
    return t


def check_margin_options(kind, *, delta: float = 0.05, beta: float = 2.0, epsilon: float = 0.0) -> MarginKind:
    """Validate a margin's kind and numbers (before any fit); returns the :class:`MarginKind`."""
    try:
        kind = MarginKind(kind) if not isinstance(kind, MarginKind) else kind
    except ValueError:
        raise ConfigError(f"kind: got {kind!r}, choose one of {[k.value for k in MarginKind]}") from None
    if not (isinstance(delta, (int, float)) and 0.0 < float(delta) < 1.0):
        raise ConfigError(f"delta: got {delta!r}, need 0 < delta < 1 (a failure probability)")
    if not (isinstance(beta, (int, float)) and float(beta) > 0.0 and math.isfinite(beta)):
        raise ConfigError(f"beta: got {beta!r}, need a finite beta > 0")
    if not (isinstance(epsilon, (int, float)) and float(epsilon) >= 0.0 and math.isfinite(epsilon)):
        raise ConfigError(f"epsilon: got {epsilon!r}, need a finite epsilon >= 0")
    return kind


def compute_margin(
    kind: MarginKind | str,
    model,
    *,
    X: Tensor | None = None,
    y: Tensor | None = None,
    se: Tensor | None = None,
    bias_bound: Tensor | None = None,
    grid: Tensor | None = None,
    domain: Box | None = None,
    delta: float = 0.05,
    beta: float = 2.0,
    epsilon: float = 0.0,
    lipschitz_delta: float | None = None,
    bias_fn=None,
) -> Margin:
    """The margin of the given ``kind`` for a fitted learner.

    ``X (N, n)``, ``y (N,)``, ``se (N,)``: the training data (``paper``); ``bias_bound (N,)``: a
    bound on each estimate's deterministic bias (default 0); ``grid (G, n)``: points of the safe set
    C (the sup is taken over them); ``domain``: the state box X (``paper`` with a GP's L_Δ, and
    ``lederer``); ``delta`` ∈ (0, 1): failure probability; ``beta`` > 0 (``beta`` kind);
    ``epsilon`` ≥ 0: Proposition 1's ε, added to every kind; ``lipschitz_delta``: a known
    Lipschitz constant of Δ (``paper``); ``bias_fn``: ``x (B, n) ↦ |bias(x)| (B,)``, the estimator's
    bias as a function of the state (:meth:`Dataset.bias_function`). ``lederer`` adds its sup over
    the grid of C (the GP learns Δ + bias, and |Δ − μ| ≤ |Δ + b − μ| + sup_C |b|); a non-zero
    ``bias_bound`` without ``bias_fn`` is refused there (the max over the training points is not a
    bound over C). ``paper`` uses ``bias_bound`` (else ``bias_fn`` at the training points) in its δ.

    Breakdown keys — ``paper``: eta, delta, theta, L, L_mu, L_delta, L_delta_source,
    fill_distance, sigma (= η + δ + 2θ), epsilon, total (= σ + ε), confidence_delta;
    ``lederer``: tau, beta, gamma, L_k, L_mu (rigorous, used), L_mu_grid (max ‖∇μ‖, reported),
    L_delta, omega, norm_Kinv, norm_alpha, delta, delta_thm31, delta_L, log_covering, sd_max,
    tau_at_grid_edge (True when the best τ is an end of the τ grid),
    epsilon, total.
    """
    kind = check_margin_options(kind, delta=delta, beta=beta, epsilon=epsilon)
    if lipschitz_delta is not None and not (float(lipschitz_delta) >= 0.0 and math.isfinite(lipschitz_delta)):
        raise ConfigError(f"lipschitz_delta: got {lipschitz_delta!r}, need a finite value >= 0")
    delta, beta, epsilon = float(delta), float(beta), float(epsilon)
    n = getattr(model, "n", None)

    if kind is MarginKind.NONE:
        return Margin(
            kind=kind,
            global_value=epsilon,
            heuristic=False,
            offset=epsilon,
            sd_coefficient=0.0,
            breakdown={"epsilon": epsilon, "total": epsilon, "note": "no learning-error margin"},
            model=model,
        )
    if getattr(model, "is_sigma_delta", False):  # Δ̂_h of a Σ model: per-entry bounds (learners/sigma.py)
        from .learners.sigma import sigma_margin

        return sigma_margin(
            kind,
            model,
            grid=_as_points(grid, n, "grid"),
            domain=domain,
            delta=delta,
            beta=beta,
            epsilon=epsilon,
        )

    grid = _as_points(grid, n, "grid")
    if domain is not None:
        if domain.dim != grid.shape[1]:
            raise ShapeError(f"domain: has dimension {domain.dim}, grid has {grid.shape[1]}")
        if not bool(domain.contains(grid, tol=1e-9 * max(domain.widths)).all()):
            raise ConfigError("grid: some points lie outside the domain box; the grid must sample C ⊂ X")

    if kind is MarginKind.BETA:
        sd = model.predict(grid).sd
        if sd is None:
            raise ModelError(
                f"beta margin: the {type(model).__name__} has no uncertainty (sd=None); use kind='paper' or 'none'"
            )
        sd_max = float(sd.max())
        return Margin(
            kind=kind,
            global_value=beta * sd_max + epsilon,
            heuristic=True,
            offset=epsilon,
            sd_coefficient=beta,
            breakdown={
                "beta": beta,
                "sd_max": sd_max,
                "epsilon": epsilon,
                "total": beta * sd_max + epsilon,
                "note": "heuristic, no guarantee: beta * s(x)",
            },
            model=model,
        )

    if domain is None:
        raise ConfigError(f"domain: required for the {kind.value!r} margin (the state box X)")

    if kind is MarginKind.PAPER:
        if bias_bound is None and bias_fn is not None:
            bias_bound = torch.as_tensor(bias_fn(_as_points(X, n, "X")), dtype=torch.float64).abs()
        return _paper_margin(
            model,
            X=X,
            y=y,
            se=se,
            bias_bound=bias_bound,
            grid=grid,
            domain=domain,
            delta=delta,
            epsilon=epsilon,
            lipschitz_delta=lipschitz_delta,
        )
    if bias_fn is not None:
        bias_max = float(torch.as_tensor(bias_fn(grid), dtype=torch.float64).abs().max())
    else:
        bias_max = 0.0
        if bias_bound is not None:
            bb = _as_vector(bias_bound, int(getattr(model, "N", len(bias_bound))), "bias_bound")
            if (bb < 0).any():
                raise ConfigError("bias_bound: must be >= 0 (a bound on |bias|)")
            if float(bb.max()) > 0.0:
                raise ConfigError(
                    "bias_fn: the lederer margin needs the estimator's bias as a function of x (its sup over C, "
                    "e.g. Dataset.bias_function(system)), not bias_bound at the training points"
                )
    return _lederer_margin(model, grid=grid, domain=domain, delta=delta, epsilon=epsilon, bias_max=bias_max)


def _paper_margin(model, *, X, y, se, bias_bound, grid, domain, delta, epsilon, lipschitz_delta) -> Margin:
    n = getattr(model, "n", grid.shape[1])
    X = _as_points(X, n, "X")
    N = X.shape[0]
    y = _as_vector(_required(y, "y"), N, "y")
    se = _as_vector(_required(se, "se"), N, "se")
    if (se < 0).any():
        raise ConfigError("se: standard errors must be >= 0")
    bias = (
        torch.zeros(N, dtype=torch.float64) if bias_bound is None else _as_vector(bias_bound, N, "bias_bound")
    )
    if (bias < 0).any():
        raise ConfigError("bias_bound: must be >= 0 (a bound on |bias|)")
    eta = float((model.predict(X).mean.to(torch.float64) - y).abs().max())
    est = float((bias + math.sqrt(2.0 / math.pi) * se).max())
    h = fill_distance(grid, X)
    L_mu = max_grad_norm(model, grid)
    notes = [
        "L_mu is the max of ||grad mu|| over the grid (a numerical sup)",
        "fill_distance is measured over the grid of C, not the continuum",
    ]
    heuristic = False
    extra: dict = {}
    if lipschitz_delta is not None:
        L_delta, source = float(lipschitz_delta), "user"
    elif _is_gp(model):
        L_delta, extra = _gp_lipschitz_delta(model, domain, delta)
        source = "lederer_thm3.2"
        notes.append(f"L_delta holds with probability >= 1 - {delta} (Lederer et al. 2019, Thm 3.2)")
    else:
        L_delta, source, heuristic = L_mu, "heuristic_max_grad_mu", True
        notes.append("heuristic: L_delta taken equal to max ||grad mu|| of the MLP; no guarantee")
    L = max(L_mu, L_delta)
    theta = L * h
    sigma = eta + est + 2.0 * theta
    total = sigma + epsilon
    breakdown = {
        "eta": eta,
        "delta": est,
        "theta": theta,
        "L": L,
        "L_mu": L_mu,
        "L_delta": L_delta,
        "L_delta_source": source,
        "fill_distance": h,
        "sigma": sigma,
        "epsilon": epsilon,
        "total": total,
        "confidence_delta": delta if source == "lederer_thm3.2" else None,
        "N": N,
        "grid_points": grid.shape[0],
        "notes": notes,
        **extra,
    }
    return Margin(
        kind=MarginKind.PAPER,
        global_value=total,
        breakdown=breakdown,
        heuristic=heuristic,
        offset=total,
        sd_coefficient=0.0,
        model=model,
    )


def _required(t, name):
    if t is None:
        raise ConfigError(f"{name}: required for the 'paper' margin")
    return t


def _lederer_margin(model, *, grid, domain, delta, epsilon, bias_max: float = 0.0) -> Margin:
    from .learners.gp import GPModel, SparseGPModel

    if isinstance(model, SparseGPModel):
        raise ModelError(
            "lederer margin: Thm 3.1 bounds the exact GP posterior, and this is a sparse (variational) GP; "
            "refit with fit_gp(..., sparse=False) on fewer points, or use kind='paper' or 'beta'"
        )
    if not isinstance(model, GPModel):
        raise ModelError(
            f"lederer margin: needs an exact GP model, got {type(model).__name__}; use kind='paper' or 'none'"
        )
    t = model.lederer_terms()
    kern, ls, s2, N = t["kernel"], t["lengthscale"], t["outputscale"], t["N"]
    delta1 = delta_L = delta / 2.0
    L_k = kernel_lipschitz(kern, ls, s2)
    L_mu = L_k * math.sqrt(N) * t["norm_alpha"]
    L_mu_grid = max_grad_norm(model, grid)
    diam = math.sqrt(sum(w * w for w in domain.widths))
    L_delta = gp_sample_lipschitz(kern, ls, s2, diameter=diam, delta_L=delta_L)
    sd = model.predict(grid).sd.to(torch.float64)
    sd_max = float(sd.max())
    r = max(domain.widths)
    c_omega = 2.0 * L_k * (1.0 + N * t["norm_Kinv"] * t["max_k"])
    best = None
    for e in torch.linspace(-24.0, -2.0, _TAU_GRID, dtype=torch.float64).tolist():
        tau = r * 10.0**e
        logM = log_covering_number(domain.widths, tau)
        b = 2.0 * (logM - math.log(delta1))
        omega = math.sqrt(tau * c_omega)
        gamma = tau * (L_mu + L_delta) + math.sqrt(b) * omega
        bound = math.sqrt(b) * sd_max + gamma
        if best is None or bound < best[0]:
            best = (bound, tau, b, gamma, omega, logM)
    bound, tau, b, gamma, omega, logM = best
    sqb = math.sqrt(b)
    breakdown = {
        "tau": tau,
        "beta": b,
        "sqrt_beta": sqb,
        "gamma": gamma,
        "L_k": L_k,
        "L_mu": L_mu,
        "L_mu_grid": L_mu_grid,
        "L_delta": L_delta,
        "omega": omega,
        "norm_Kinv": t["norm_Kinv"],
        "norm_alpha": t["norm_alpha"],
        "max_k": t["max_k"],
        "delta": delta,
        "delta_thm31": delta1,
        "delta_L": delta_L,
        "log_covering": logM,
        "covering": "prod_i ceil(w_i sqrt(n) / (2 tau))",
        "sd_max": sd_max,
        "r_max_edge": r,
        "diameter": diam,
        "tau_grid": [r * 1e-24, r * 1e-2, _TAU_GRID],
        "tau_at_grid_edge": bool(tau <= r * 1e-24 * (1 + 1e-9) or tau >= r * 1e-2 * (1 - 1e-9)),
        "epsilon": epsilon,
        "estimator_bias": bias_max,
        "total": bound + bias_max + epsilon,
        "kernel": kern,
        "N": N,
        "notes": [
            "Delta is assumed to be a sample of the fitted GP prior (hyper-parameters as fitted)",
            "delta split by a union bound: delta/2 for Thm 3.1, delta/2 for the Lipschitz constant (Thm 3.2)",
            "Thm 3.1 needs zero-mean noise: with a biased estimator the GP learns Delta + bias, so the sup over "
            "the grid of C of the estimator's bias |b(x)| is added (|Delta - mu| <= |Delta + b - mu| + sup_C|b|)",
        ]
        + (
            [
                "Matern-5/2 has fewer than the 4 derivatives Thm 3.2 assumes; its proof needs only Lipschitz "
                "derivative kernels, which hold"
            ]
            if kern == "matern52"
            else []
        ),
    }
    return Margin(
        kind=MarginKind.LEDERER,
        global_value=bound + bias_max + epsilon,
        breakdown=breakdown,
        heuristic=False,
        offset=gamma + bias_max + epsilon,
        sd_coefficient=sqb,
        model=model,
    )


def evaluate(model, margin: Margin, grid: Tensor, true_delta: Tensor) -> dict:
    """Errors of ``model`` against the true Δ on ``grid (G, n)`` (``true_delta (G,)``).

    Returns ``sup_error``, ``rmse``, ``sup_abs_delta``, ``max_excess`` (max of |μ − Δ| − m(x);
    ≤ 0 when the margin covers everywhere), ``margin_global`` and ``coverage``: fractions of grid
    points with |μ − Δ| ≤ m(x) (``margin``) and ≤ k·s(x) (``1sd``, ``2sd``, ``3sd``; None when the
    model has no uncertainty).
    """
    grid = _as_points(grid, getattr(model, "n", None), "grid")
    true_delta = _as_vector(true_delta, grid.shape[0], "true_delta")
    pred = model.predict(grid)
    err = (pred.mean.to(torch.float64) - true_delta).abs()
    m = margin.pointwise(grid).to(torch.float64)
    cov = {"margin": float((err <= m).double().mean())}
    for k in (1, 2, 3):
        cov[f"{k}sd"] = (
            None if pred.sd is None else float((err <= k * pred.sd.to(torch.float64)).double().mean())
        )
    return {
        "sup_error": float(err.max()),
        "rmse": float(err.pow(2).mean().sqrt()),
        "sup_abs_delta": float(true_delta.abs().max()),
        "max_excess": float((err - m).max()),
        "margin_global": margin.global_value,
        "margin_kind": margin.kind.value,
        "grid_points": int(grid.shape[0]),
        "coverage": cov,
    }
