r"""The ``band`` margin: a posterior-sampled simultaneous one-sided band, stored as a per-cell lookup table.

What it bounds. The filter needs ``Δ(x) ≥ μ(x) − m(x)`` at **every** x of C, simultaneously, with probability
≥ 1 − δ. This module builds such an m from the fitted GP's own posterior (design notes
``notes/valid-tight-margins.md`` §The primary construction):

1. **Grid.** A tensor grid over the cells that cover C (the cells within the spacing of the given points of C,
   which must sample C densely: ``System.margin_grid``), spacing ``h_i = min(ℓ_i, data spacing)/12`` widened
   uniformly until at most ``max_nodes`` nodes remain (the continuum term below pays for a coarser grid).
2. **Rank argument.** The posterior error ``e = Δ − μ`` on the nodes G is ``N(0, K_G)``. With ``L Lᵀ = K_G + jI``
   (dense Cholesky, jitter ``j`` escalated from ``1e-8·min σ²``) draw ``e_s = L z_s`` (s = 1..S) and take
   ``T_s = max_g (−e_s(g))/σ(g)``, ``c = T_(k)``, ``k = ⌈(1 − δ₁)(S + 1)⌉``. The true error plus an
   independent ``√j ξ₀`` is exchangeable with the S draws, so ``P(μ − Δ ≤ c σ + √j|ξ₀| on G) ≥ 1 − δ₁`` for
   every S (the Monte-Carlo-test argument); ``√j|ξ₀(g)| ≤ √j Φ⁻¹(1 − δ₃/(2|G|))`` on all of G with probability
   ≥ 1 − δ₃ bounds the jitter's effect (an absolute term).
3. **Continuum.** On a cell Q the multilinear interpolant ``I_Q e`` of the corner errors is a convex
   combination of them, and ``|e − I_Q e| ≤ Σ_i (h_i²/8) sup_Q |∂_ii e|``. ``sup_Q |∂_ii e|`` is bounded by the
   posterior SD of ``∂_ii e`` at the corners at the two-sided union quantile over corners × dimensions (δ₂/2),
   plus half the cell diagonal times a Lipschitz constant of ``∂_ii e``: the **crude** higher-order term, the
   prior SD of ``∇∂_ii f`` at the union quantile over cells × dimensions (δ₂/2) — a plug-in, not a proven sup
   (it multiplies h², so its crudeness costs little). RBF kernels only; with Matérn-5/2 (no third derivative)
   the term is left out and the claim is on the grid.
4. **Table.** ``m(x) = c · max_{g ∈ corners(Q)} σ(g) + η_Q + jitter term (+ sup_C|estimator bias| + ε)`` per
   cell, looked up by index arithmetic (:class:`CellTable`: batched, no GP call). Outside the tabulated cells
   (outside C) the table returns its largest value, which carries no guarantee there.
5. **Hyper-parameters** (``hyper="laplace"``, default): a Laplace approximation of p(θ | y) in the fit's
   log-hyper-parameters (:mod:`ddscbf_gp.learners._exact_mll`; parameters at a bound stay fixed, SDs capped at
   :data:`HYPER_SD_CAP`) as the proposal of a sampling-importance-resampling step: :data:`HYPER_PROPOSALS` ×
   ``hyper_samples`` proposals, weighted by likelihood over proposal density (a flat prior on the
   log-hyper-parameters), ``hyper_samples`` resampled. Where the likelihood is flat at the fit (hyper-parameters
   the data do not identify, e.g. the residual of a basis that fits Σ exactly) the quadratic approximation is
   poor and the capped Laplace alone puts mass where the likelihood has fallen by e⁻¹⁵; the weights remove it.
   The posterior is truncated to the proposal's reach (the cap). Each distinct θ_m gets draws in proportion to
   its count, ``e_s = (μ_θm − μ̂) + L_θm z_s``, standardised by the ML-II σ; c is then the quantile under the
   mixture over those θ_m (an approximation of the hierarchical posterior). The plug-in c (θ fixed at ML-II)
   is computed beside it and reported.
6. **Σ-mode** (a :class:`~ddscbf_gp.learners.sigma.SigmaDelta`): one band on ``e_h = Σ_e w_e e_e``
   (``w_kk = ½∂_kk h``, ``w_kl = ∂_kl h``). The entries are fitted to targets of the same transitions, whose noise is
   correlated (``Cov(T_kl, T_mn) = Σ_kmΣ_ln + Σ_knΣ_lm``, :func:`target_correlation`, at the fitted Σ̂): where a cross
   term is non-zero each entry's error is drawn as its prior part minus ``A_e√D_e ξ_e`` (:func:`_split_draws`, A the
   posterior mean's linear smoother, D the fit's noise variances) with ξ correlated across entries cell by cell, and
   ``σ_h² = Σ_e w_e² σ_e²`` gains the cross terms of the noise parts; otherwise (a diagonal Σ with structural zeros,
   one learned entry) the entries are independent and standardised by ``√(Σ_e w_e² σ_e²)``; the
   per-entry draws are cached on the Σ model (:func:`entry_draws`) so a second barrier reuses them, and
   :func:`band_margins` puts the max over a family of barriers into T_s (one c, one event for all). The
   continuum term treats w as constant on a cell: exact for a quadratic barrier; when ∇²h varies over a cell
   the claim is stated on the grid.

Assumptions (the same as the Lederer margin's): Δ (each Σ entry) is a draw of the fitted GP prior (with the
hyper-parameters as fitted, or from the Laplace hyperposterior), the noise is Gaussian with the stated
variances, each input depends only on earlier data; the given points sample C densely (every point of C lies
within their spacing of one of them); plus the crude higher-order term of step 3. Under these the claim is
"uniform on C" (``breakdown["claim"] == "continuum"``) or "on the grid nodes" (``"grid"``).
"""

from __future__ import annotations

import math
import warnings
import zlib
from dataclasses import dataclass
from statistics import NormalDist

import numpy as np
import torch
from torch import Tensor

from ..errors import ConfigError, MarginWarning, ModelError, ShapeError
from ..learners.sigma import SigmaDelta
from .core import Margin, MarginKind

__all__ = [
    "BAND_DRAWS",
    "BAND_MAX_NODES",
    "BAND_HYPER_SAMPLES",
    "BAND_MIN_DRAWS",
    "HYPER_PROPOSALS",
    "BAND_DELTA_SPLIT",
    "HYPER_SD_CAP",
    "CellTable",
    "BandGrid",
    "band_grid",
    "band_margin",
    "band_margins",
    "band_constant",
    "posterior_covariance",
    "laplace_hypers",
    "warn_if_few_draws",
    "entry_draws",
]

#: Posterior error draws S (the rank argument holds for any S ≥ 1/δ₁ − 1; more draws only steady c).
BAND_DRAWS = 1999
#: Largest number of grid nodes (one dense G × G Cholesky per hyper-parameter value).
BAND_MAX_NODES = 4000
#: Laplace hyper-parameter values θ_m (each costs one Cholesky of K_G; 4 against 8 moved c by its seed-to-seed
#: spread and halved the construction: docs/decisions.md).
BAND_HYPER_SAMPLES = 4
#: δ = δ₁ (the band on the grid) + δ₂ (the continuum term) + δ₃ (the jitter term), as shares of δ.
BAND_DELTA_SPLIT = {"grid": 0.89, "continuum": 0.10, "jitter": 0.01}
#: the band warns (:class:`~ddscbf_gp.errors.MarginWarning`) when its continuum term exceeds the posterior band
#: c·σ in the median cell: a grid too coarse for the dimension (the node cap in n ≥ 4), not the data, sets m
ETA_DOMINATES = 1.0
#: Cap on the Laplace SD of each log-hyper-parameter (a flat likelihood direction would otherwise give
#: hyper-parameters many orders of magnitude away).
HYPER_SD_CAP = 1.0
#: Laplace proposals per resampled hyper-parameter value (each costs one marginal-likelihood evaluation).
HYPER_PROPOSALS = 8
_NORMAL = NormalDist()


def _generator(seed: int, name: str) -> torch.Generator:
    """A torch generator from the ``SeedSequence`` child of ``seed`` named ``name``."""
    ss = np.random.SeedSequence(int(seed), spawn_key=(zlib.crc32(name.encode()),))
    return torch.Generator().manual_seed(int(ss.generate_state(1, dtype=np.uint64)[0] >> np.uint64(1)))


# ------------------------------------------------------------------------------------------------
# the lookup table
# ------------------------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class CellTable:
    """m(x) per cell of a tensor grid: ``low (n,)``, ``step (n,)``, ``shape`` (cells per dimension),
    ``values (prod(shape),)`` (row-major), ``outside`` (the value off the tabulated cells) and ``sd``
    ``(prod(shape),)``: the band's max-corner posterior SD per cell (NaN off the tabulated cells), kept so that
    checks can rebuild the table with another c."""

    low: Tensor
    step: Tensor
    shape: tuple
    values: Tensor
    outside: float
    sd: Tensor | None = None

    def __post_init__(self) -> None:
        strides, s = [], 1
        for m in reversed(self.shape):
            strides.append(s)
            s *= int(m)
        object.__setattr__(self, "_strides", torch.tensor(list(reversed(strides)), dtype=torch.long))
        object.__setattr__(self, "_shape_t", torch.tensor([int(m) for m in self.shape], dtype=torch.long))
        object.__setattr__(self, "_py", (self.low.tolist(), self.step.tolist(), list(self.shape)))
        object.__setattr__(self, "_vals_py", None)

    @property
    def n(self) -> int:
        return int(self.low.shape[0])

    def lookup(self, x: Tensor) -> Tensor:
        """m at ``x (B, n)`` → ``(B,)`` float64: index arithmetic, no GP call."""
        if not isinstance(x, Tensor) or x.ndim != 2 or x.shape[1] != self.n:
            shape = tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__
            raise ShapeError(f"x: got {shape}, expected (B, {self.n})")
        idx = torch.floor((x.to(torch.float64) - self.low) / self.step).long()
        inside = ((idx >= 0) & (idx < self._shape_t)).all(dim=1)
        flat = (idx.clamp(min=0).minimum(self._shape_t - 1) * self._strides).sum(dim=1)
        return torch.where(inside, self.values[flat], torch.full_like(self.values[flat], self.outside))

    def lookup_one(self, xs) -> float:
        """m at one state given as n floats (the single-state hot path)."""
        if self._vals_py is None:
            object.__setattr__(self, "_vals_py", self.values.tolist())
        low, step, shape = self._py
        flat = 0
        for v, lo, st, m in zip(xs, low, step, shape, strict=True):
            i = math.floor((v - lo) / st)
            if i < 0 or i >= m:
                return self.outside
            flat = flat * m + i
        return self._vals_py[flat]

    def state(self) -> dict:
        return {
            "low": self.low.clone(),
            "step": self.step.clone(),
            "shape": [int(m) for m in self.shape],
            "values": self.values.clone(),
            "outside": float(self.outside),
            "sd": None if self.sd is None else self.sd.clone(),
        }

    @classmethod
    def from_state(cls, d: dict) -> CellTable:
        return cls(
            low=torch.as_tensor(d["low"], dtype=torch.float64),
            step=torch.as_tensor(d["step"], dtype=torch.float64),
            shape=tuple(int(m) for m in d["shape"]),
            values=torch.as_tensor(d["values"], dtype=torch.float64),
            outside=float(d["outside"]),
            sd=None if d.get("sd") is None else torch.as_tensor(d["sd"], dtype=torch.float64),
        )


# ------------------------------------------------------------------------------------------------
# the grid of C
# ------------------------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class BandGrid:
    """Cells covering C and their nodes: ``nodes (G, n)``, ``corners (Q, 2ⁿ)`` node indices of each active
    cell, ``cells (Q,)`` their flat indices in the full tensor grid, ``low``, ``step``, ``shape``."""

    nodes: Tensor
    corners: Tensor
    cells: Tensor
    low: Tensor
    step: Tensor
    shape: tuple
    rule_step: Tensor
    sample_spacing: float


def _dilate(mask: Tensor, k: list[int]) -> Tensor:
    """Separable max filter of a bool tensor: ``k[i]`` cells either side along dimension i."""
    out = mask.clone()
    for d, kd in enumerate(k):
        acc = out.clone()
        for s in range(1, kd + 1):
            if s >= out.shape[d]:
                break
            a = out.narrow(d, s, out.shape[d] - s)
            acc.narrow(d, 0, out.shape[d] - s).logical_or_(a)
            b = out.narrow(d, 0, out.shape[d] - s)
            acc.narrow(d, s, out.shape[d] - s).logical_or_(b)
        out = acc
    return out


def _sample_spacing(points: Tensor, chunk: int = 2048) -> float:
    """Max over the points of the distance to their nearest other point (the spacing of the sample of C)."""
    if points.shape[0] < 2:
        return 0.0
    best = 0.0
    for s in range(0, points.shape[0], chunk):
        d = torch.cdist(points[s : s + chunk], points)
        d[torch.arange(d.shape[0]), torch.arange(s, s + d.shape[0])] = math.inf
        best = max(best, float(d.min(dim=1).values.max()))
    return best


def band_grid(
    points: Tensor, domain, lengthscale: Tensor, data_spacing: float, *, max_nodes: int
) -> BandGrid:
    """The tensor grid of the band over the cells within the spacing of ``points (P, n)`` (a dense sample of C).

    ``lengthscale (n,)`` in original units, ``data_spacing`` (the typical distance between training inputs):
    the rule ``h_i = min(ℓ_i, data_spacing)/12``, widened by a common factor until ≤ ``max_nodes`` nodes.
    """
    n = points.shape[1]
    r0 = _sample_spacing(points)
    lo = points.min(dim=0).values - r0
    hi = points.max(dim=0).values + r0
    if domain is not None:
        dlo, dhi = domain.tensors(dtype=torch.float64)
        lo, hi = torch.maximum(lo, dlo), torch.minimum(hi, dhi)
    width = (hi - lo).clamp_min(1e-12)
    rule = (
        torch.minimum(torch.as_tensor(lengthscale, dtype=torch.float64), torch.tensor(float(data_spacing)))
        / 12
    )
    step = rule.clone()
    prev: list | None = None
    for _ in range(400):
        shape = [max(1, int(math.ceil(float(w / s) - 1e-9))) for w, s in zip(width, step, strict=True)]
        if shape == prev:  # the widening did not change the cell counts: widen further
            step = step * 1.03
            continue
        prev = shape
        if math.prod(shape) > 50 * max_nodes:
            step = step * (math.prod(shape) / (50 * max_nodes)) ** (1 / n)
            continue
        st = width / torch.tensor(shape, dtype=torch.float64)
        idx = torch.floor((points - lo) / st).long().clamp(min=0)
        idx = torch.minimum(idx, torch.tensor(shape) - 1)
        mask = torch.zeros(shape, dtype=torch.bool)
        mask[tuple(idx.T)] = True
        mask = _dilate(mask, [int(math.ceil(r0 / float(s) - 1e-9)) for s in st])
        nodes_mask = torch.zeros([m + 1 for m in shape], dtype=torch.bool)
        for corner in range(2**n):
            sl = tuple(slice(1, None) if (corner >> d) & 1 else slice(0, -1) for d in range(n))
            nodes_mask[sl] |= mask
        G = int(nodes_mask.sum())
        if G <= max_nodes:
            break
        step = st * (G / max_nodes) ** (1 / n) * 1.01
    else:  # pragma: no cover - the loop shrinks geometrically
        raise ConfigError(f"max_nodes: got {max_nodes}, too few nodes for a grid of C")
    node_id = torch.full(nodes_mask.shape, -1, dtype=torch.long)
    node_id[nodes_mask] = torch.arange(G)
    grids = torch.meshgrid(
        *[lo[d] + st[d] * torch.arange(shape[d] + 1, dtype=torch.float64) for d in range(n)], indexing="ij"
    )
    nodes = torch.stack([g[nodes_mask] for g in grids], -1)
    cell_idx = mask.nonzero()  # (Q, n)
    corners = []
    for corner in range(2**n):
        off = torch.tensor([(corner >> d) & 1 for d in range(n)], dtype=torch.long)
        corners.append(node_id[tuple((cell_idx + off).T)])
    flat = torch.zeros(cell_idx.shape[0], dtype=torch.long)
    for d in range(n):
        flat = flat * shape[d] + cell_idx[:, d]
    return BandGrid(
        nodes=nodes,
        corners=torch.stack(corners, -1),
        cells=flat,
        low=lo,
        step=st,
        shape=tuple(shape),
        rule_step=rule,
        sample_spacing=r0,
    )


# ------------------------------------------------------------------------------------------------
# posterior quantities of one exact GP on the grid (normalised space)
# ------------------------------------------------------------------------------------------------


def posterior_covariance(post, Zg: Tensor) -> tuple[Tensor, Tensor]:
    """``(mean (G,), K_G (G, G))`` of the exact posterior ``post`` at ``Zg (G, n)`` (normalised units; the
    explicit basis' posterior coefficient covariance included, R&W eq. 2.41). Formed in place; symmetric up to
    the rounding of the products (the Cholesky factorisation reads the lower triangle)."""
    from ..learners.kernels import basis_features, kernel_matrix

    C = kernel_matrix(post.kind, Zg, Zg, post.lengthscale, post.outputscale)
    k = kernel_matrix(post.kind, post.Z, Zg, post.lengthscale, post.outputscale)  # (N, G)
    mean = post.constant + k.T @ post.alpha
    V = torch.linalg.solve_triangular(post.L, k, upper=False)
    C.addmm_(V.T, V, alpha=-1.0)
    if post.basis:
        phi = basis_features(Zg, post.basis[0])
        mean = mean + phi @ post.basis_weights
        R = torch.linalg.solve_triangular(post.LM, phi.T - post.B.T @ V, upper=False)
        C.addmm_(R.T, R)
    return mean, C


def posterior_smoother(post, Zg: Tensor) -> Tensor:
    """``A (G, N)`` with ``μ(z_g) − c = A (y − c)`` for the exact posterior ``post`` at ``Zg (G, n)`` (normalised
    units; with an explicit basis ``A = [Vᵀ + R_gᵀ M⁻¹ B_Φᵀ] L⁻¹``, ``V = L⁻¹k``, ``R_g = φ_g − B_Φᵀ V``, the
    posterior mean of R&W eq. 2.41 being linear in the targets)."""
    from ..learners.kernels import basis_features, kernel_matrix

    k = kernel_matrix(post.kind, post.Z, Zg, post.lengthscale, post.outputscale)  # (N, G)
    V = torch.linalg.solve_triangular(post.L, k, upper=False)
    X = V.T
    if post.basis:
        phi = basis_features(Zg, post.basis[0])
        Rg = phi.T - post.B.T @ V  # (p, G)
        MinvBt = torch.cholesky_solve(post.B.T, post.LM)  # (p, N)
        X = X + Rg.T @ MinvBt
    return torch.linalg.solve_triangular(post.L.T, X.T, upper=True).T


def _split_draws(post, Zg: Tensor, C: Tensor, z: Tensor, noise: Tensor, skip_below: float = 0.0):
    """Posterior error draws ``(S, G)`` (normalised) as ``u − A(√D ∘ ξ)``: the error of the posterior mean is the
    prior part ``u = (f − c)(z_g) − A (f − c)(Z)``, independent of the targets' noise ε, minus ``A ε``; so
    ``Cov(u) = C − A D Aᵀ`` (D the noise variances of the fit, jitter included) and ``ξ = noise (S, N)`` may be
    correlated with another entry's (targets of the same transitions). Returns ``(draws (S, G), j (the jitter of the prior part's factor), A√D (G, N))``."""
    A = posterior_smoother(post, Zg)
    D = post.noise + post.jitter
    P = C.clone()
    P.addmm_(A * D, A.T, alpha=-1.0)
    L, j = _cholesky_with_jitter(P, P.diagonal().clamp_min(0.0).sqrt(), skip_below=skip_below)
    load = A * D.sqrt()
    e = (L.float() @ z.float()) - load.float() @ noise.T.float()
    return e.T, j, load


def _second_derivative_sd(post, Zg: Tensor) -> Tensor | None:
    """Posterior SD of ``∂²e/∂z_i²`` at ``Zg (G, n)`` → ``(G, n)`` (RBF only; None otherwise)."""
    from ..learners.kernels import kernel_matrix

    if post.kind != "rbf":
        return None
    ls, os_ = post.lengthscale, post.outputscale
    k = kernel_matrix(post.kind, Zg, post.Z, ls, os_)  # (G, N)
    out = []
    n = Zg.shape[1]
    for i in range(n):
        u = (Zg[:, i : i + 1] - post.Z[:, i]) / ls[i]
        kii = k * (u * u - 1.0) / ls[i] ** 2  # ∂²k/∂z_i² (G, N)
        V = torch.linalg.solve_triangular(post.L, kii.T, upper=False)
        var = 3.0 * os_ / ls[i] ** 4 - (V * V).sum(0)
        if post.basis:
            d2 = torch.zeros(Zg.shape[0], post.Phi.shape[1], dtype=torch.float64)
            if post.basis[0] >= 2:
                col = 1 + n + sum(n - j for j in range(i))  # the c_i² column of basis_features
                d2[:, col] = 2.0
            R = torch.linalg.solve_triangular(post.LM, d2.T - post.B.T @ V, upper=False)
            var = var + (R * R).sum(0)
        out.append(var.clamp_min(0.0).sqrt())
    return torch.stack(out, -1)


def _third_derivative_prior_sd(post) -> Tensor | None:
    """Prior SD of ``‖∇ ∂²f/∂z_i²‖`` per i ``(n,)`` for the RBF part: √(15 s²/ℓ_i⁶ + Σ_{j≠i} 3 s²/(ℓ_i⁴ ℓ_j²))
    (a quadratic basis has no third derivative)."""
    if post.kind != "rbf":
        return None
    ls, os_ = post.lengthscale, post.outputscale
    inv2 = 1.0 / ls**2
    return torch.sqrt(os_ * inv2**2 * (15.0 * inv2 + 3.0 * (inv2.sum() - inv2)))


def _cholesky_with_jitter(C: Tensor, sd: Tensor, *, skip_below: float = 0.0) -> tuple[Tensor, float]:
    """``(L, j)`` with ``L Lᵀ = C + jI``, j escalated ×10 from ``1e-8·min σ²`` (a floor of 1e-14·max σ²).

    The rungs are tried in order (a rung that fails usually fails at an early pivot, cheaply; bisecting would
    pay whole factorisations of the rungs that work) in one work buffer: ``C`` copied in and j added to its
    diagonal, no G × G temporaries per rung. ``skip_below``: rungs below it are not tried (a covariance of a
    nearby hyper-parameter value starts near the rung its neighbour needed). A factorisation is accepted when
    its diagonal is finite: a non-finite entry of row i enters ``L_ii = √(A_ii − Σ_k L_ik²)``."""
    base = max(float(sd.min()) ** 2, 1e-14 * float(sd.max()) ** 2, 1e-300)
    j = 1e-8 * base
    while j * 10.0 <= skip_below:
        j *= 10.0
    A = torch.empty_like(C)
    for _ in range(12):
        A.copy_(C)
        A.diagonal().add_(j)
        L, info = torch.linalg.cholesky_ex(A)
        if int(info) == 0 and bool(torch.isfinite(L.diagonal()).all()):
            return L, j
        j *= 10.0
    raise ModelError(
        "band margin: the posterior covariance on the grid is not positive definite even with jitter "
        f"{j / 10:.3g}; refit the GP (learn_additional_noise=True) or use margin='lederer'"
    )


#: fewest draws per point whose standard errors the band takes as the noise variances (see
#: :func:`warn_if_few_draws`)
BAND_MIN_DRAWS = 100


def warn_if_few_draws(kind, counts: Tensor) -> None:
    """A :class:`~ddscbf_gp.errors.MarginWarning` when the ``band`` is built on Algorithm-1 estimates from fewer
    than :data:`BAND_MIN_DRAWS` draws at some point: the GP takes each point's SE as its known noise SD, but from a
    handful of draws the SE of a skewed quadratic-variation mean is itself rough and correlated with the mean, so
    the band's "noise with the stated variances" does not hold and its c is too small (docs/decisions.md)."""
    kind = getattr(kind, "value", kind)
    fewest = int(counts.min()) if counts.numel() else 0
    if kind == "band" and fewest < BAND_MIN_DRAWS:
        warnings.warn(
            MarginWarning(
                f"margin: the band takes the per-point SEs as noise variances, but some point has {fewest} draws "
                f"(< {BAND_MIN_DRAWS}); collect more draws per point (fewer points) or use margin='lederer'"
            ),
            stacklevel=3,
        )


# ------------------------------------------------------------------------------------------------
# the Laplace hyperposterior
# ------------------------------------------------------------------------------------------------


def laplace_hypers(model, samples: int, gen: torch.Generator) -> tuple[list, dict]:
    """``samples`` hyper-parameter values ``(lengthscale (n,), outputscale, constant, add_noise)`` from the
    Laplace approximation of p(θ | y) at the ML-II fit of the exact GP ``model`` (normalised space), and info.

    The Hessian of the negative log marginal likelihood is taken by central differences of its analytic
    gradient (:class:`ddscbf_gp.learners._exact_mll.ExactMLL`); parameters at a box bound stay fixed; the
    covariance is the inverse Hessian with eigenvalues floored and SDs capped at :data:`HYPER_SD_CAP`. That
    Gaussian is the proposal: :data:`HYPER_PROPOSALS` × ``samples`` draws, importance weights
    ``L(θ)/q(θ)`` (flat prior on the log-hyper-parameters), ``samples`` values resampled with replacement (a
    value drawn twice appears twice).
    """
    from ..learners.gp_fit import _exact_objective

    post = model._post
    add = float(model.additional_noise_normalised)
    learn_noise = add > 0.0
    base_noise = post.noise - add
    fun = _exact_objective(
        post.Z,
        post.y,
        base_noise,
        kernel=post.kind,
        mean=model.mean_kind,
        learn_additional_noise=learn_noise,
        basis=post.basis,
    )
    lay = fun.layout
    th0 = lay.pack(post.lengthscale, post.outputscale, post.constant, add)
    bounds = lay.bounds()
    free = [
        k
        for k, (lo, hi) in enumerate(bounds)
        if not ((lo is not None and th0[k] <= lo + 1e-6) or (hi is not None and th0[k] >= hi - 1e-6))
    ]
    N = post.Z.shape[0]
    info: dict = {"free": len(free), "parameters": lay.size}
    if not free:
        return [], {**info, "note": "every hyper-parameter at a bound: none sampled"}
    eps = 1e-4
    H = np.zeros((len(free), len(free)))
    for a, k in enumerate(free):
        tp, tm = th0.copy(), th0.copy()
        tp[k] += eps
        tm[k] -= eps
        gp_, gm_ = fun(tp)[1], fun(tm)[1]
        if gp_ is None or gm_ is None:
            return [], {**info, "note": "the marginal likelihood is not finite next to the fit: none sampled"}
        H[a] = N * (gp_[free] - gm_[free]) / (2 * eps)
    H = 0.5 * (H + H.T)
    ev, U = np.linalg.eigh(H)
    floor = 1.0 / HYPER_SD_CAP**2
    cov = (U / np.maximum(ev, floor)) @ U.T
    sd = np.sqrt(np.diag(cov))
    scale = np.minimum(1.0, HYPER_SD_CAP / sd)
    cov = cov * np.outer(scale, scale)
    Lc = np.linalg.cholesky(cov + 1e-14 * np.eye(len(free)))
    P = HYPER_PROPOSALS * samples
    z = torch.randn(P, len(free), generator=gen, dtype=torch.float64).numpy()
    f0 = float(fun(th0)[0])
    proposals, logw, dnll = [], np.full(P, -np.inf), np.full(P, np.inf)
    for s in range(P):
        th = th0.copy()
        th[free] += Lc @ z[s]
        th = lay.clip(th)
        proposals.append(th)
        val = fun(th)[0]
        if val is not None and np.isfinite(val):  # log L(θ)/q(θ) up to a constant (fun is the mean NLL)
            dnll[s] = N * (float(val) - f0)
            logw[s] = -dnll[s] + 0.5 * float(z[s] @ z[s])
    if not np.isfinite(logw).any():
        return [], {**info, "note": "the marginal likelihood is not finite at any proposal: none sampled"}
    w = np.exp(logw - logw.max())
    w /= w.sum()
    pick = torch.multinomial(torch.as_tensor(w), samples, replacement=True, generator=gen).tolist()
    out = [lay.unpack(proposals[k]) for k in sorted(pick)]
    info.update(
        {
            "sd_log": np.sqrt(np.diag(cov)).tolist(),
            "hessian_min_eig": float(ev.min()),
            "proposals": P,
            "effective_sample_size": float(1.0 / (w**2).sum()),
            "distinct": len(set(pick)),
            # the total negative log-likelihood above the fit's, over the proposals and the values kept
            "dnll_max_proposals": float(dnll[np.isfinite(dnll)].max()),
            "dnll_max_resampled": float(max(dnll[k] for k in pick)),
        }
    )
    return out, info


# ------------------------------------------------------------------------------------------------
# draws of one GP's posterior error on the grid
# ------------------------------------------------------------------------------------------------


def _same(a, b) -> bool:
    """Whether two hyper-parameter components (tensors or floats) are equal."""
    return bool(torch.equal(torch.as_tensor(a), torch.as_tensor(b)))


def _gp_draws(
    model,
    x_nodes: Tensor,
    *,
    draws: int,
    hyper: str,
    hyper_samples: int,
    seed: int,
    noise: Tensor | None = None,
) -> dict:
    """Posterior error draws of the exact GP ``model`` at ``x_nodes (G, n)`` in original units.

    Returns ``plugin (S, G)`` (θ at ML-II), ``hyper (S, G)`` or None (the Laplace mixture), ``sd (G,)`` (ML-II
    posterior SD), ``jitter`` (max √j over the factorisations, original units), ``d2 (G, n)`` and ``d3 (n,)``
    (second-derivative posterior SD and third-derivative prior SD, z units, max over the θ used; or None) and
    ``x_width (n,)``, ``y_scale``. ``noise (S, N)``: standard-normal noise of the targets, shared draw by draw with
    the other entries of a Σ model whose targets are correlated with these (:func:`entry_draws`); the draws are
    then split into prior part and noise part (:func:`_split_draws`) and ``loading (G, N)`` = A√D (original
    units) gives the cross-covariances.
    """
    from ..learners.posterior import ExactPosterior

    post = model._post
    Zg = model._to_z(x_nodes)
    ys = float(model.y_scale)
    mean_hat, C = posterior_covariance(post, Zg)
    sd_n = C.diagonal().clamp_min(0.0).sqrt()
    gen = _generator(seed, "band-draws")
    load = None
    if noise is None:
        L, j = _cholesky_with_jitter(C, sd_n)
        z = torch.randn(Zg.shape[0], draws, generator=gen, dtype=torch.float64)
        plugin = (L.float() @ z.float()).T * ys  # float32: the draws enter only a max statistic
    else:
        z = torch.randn(Zg.shape[0], draws, generator=gen, dtype=torch.float64)
        e, j, load = _split_draws(post, Zg, C, z, noise)
        plugin, load = e * ys, load * ys
    jit = math.sqrt(j) * ys
    d2 = _second_derivative_sd(post, Zg)
    d3 = _third_derivative_prior_sd(post)
    out = {
        "plugin": plugin,
        "hyper": None,
        "sd": sd_n * ys,
        "x_width": model.x_width,
        "y_scale": ys,
        "loading": load,
    }
    hinfo: dict = {"mode": hyper}
    if hyper == "laplace":
        thetas, hinfo2 = laplace_hypers(model, hyper_samples, _generator(seed, "band-hyper"))
        hinfo.update(hinfo2)
        if thetas:
            groups: list = []  # distinct resampled values (consecutive), each with its count
            for th in thetas:
                if groups and all(_same(a, b) for a, b in zip(groups[-1][0], th, strict=True)):
                    groups[-1][1] += 1
                else:
                    groups.append([th, 1])
            M = len(thetas)
            per = [draws * k // M for _, k in groups]
            per[0] += draws - sum(per)
            chunks = []
            row = 0
            for ((ls, os_, const, add), _), S_m in zip(groups, per, strict=True):
                pm = ExactPosterior(
                    post.kind,
                    post.Z,
                    post.y,
                    post.noise - float(model.additional_noise_normalised) + add,
                    ls,
                    os_,
                    const,
                    jitter=None,
                    basis=post.basis,
                )
                mean_m, C_m = posterior_covariance(pm, Zg)
                z_m = torch.randn(Zg.shape[0], S_m, generator=gen, dtype=torch.float64)
                if noise is None:
                    L_m, j_m = _cholesky_with_jitter(
                        C_m, C_m.diagonal().clamp_min(0.0).sqrt(), skip_below=j / 100.0
                    )
                    e_m = (L_m.float() @ z_m.float()).T
                else:
                    e_m, j_m, _ = _split_draws(pm, Zg, C_m, z_m, noise[row : row + S_m], skip_below=j / 100.0)
                row += S_m
                jit = max(jit, math.sqrt(j_m) * ys)
                chunks.append((e_m + (mean_m - mean_hat).float()) * ys)
                if d2 is not None:
                    d2 = torch.maximum(d2, _second_derivative_sd(pm, Zg))
                    d3 = torch.maximum(d3, _third_derivative_prior_sd(pm))
            out["hyper"] = torch.cat(chunks, 0)
            hinfo["samples"] = len(thetas)
    out.update({"jitter": jit, "d2": d2, "d3": d3, "hyper_info": hinfo})
    return out


def entry_draws(sigma, x_nodes: Tensor, *, draws: int, hyper: str, hyper_samples: int, seed: int) -> dict:
    """Per learned Σ entry the draws of :func:`_gp_draws` at ``x_nodes``, cached on the Σ model (keyed by the
    nodes, S, hyper mode and seed) so that every barrier of the same Σ model shares them."""
    key = (
        zlib.crc32(x_nodes.contiguous().numpy().tobytes()),
        tuple(x_nodes.shape),
        draws,
        hyper,
        hyper_samples,
        seed,
    )
    cache = getattr(sigma, "_band_cache", None)
    if cache is None:
        cache = {}
        sigma._band_cache = cache
    if key not in cache:
        cache.clear()  # one grid at a time: the draws are E × S × G numbers
        corr = target_correlation(sigma)
        noise = None
        if (
            corr is not None
        ):  # targets of the same transitions: one noise vector per draw, shared by the entries
            vals, vecs = torch.linalg.eigh(corr)  # (N, E), (N, E, E); R may be singular (rank-one b)
            F = vecs * vals.clamp_min(0.0).sqrt().unsqueeze(-2)
            xi = torch.randn(
                draws,
                corr.shape[0],
                corr.shape[1],
                generator=_generator(seed, "band-noise"),
                dtype=torch.float64,
            )
            noise = torch.einsum("nab,snb->sna", F, xi)  # (S, N, E): Cov over a = R(cell)
        cache[key] = {
            i: _gp_draws(
                sigma.models[i],
                x_nodes,
                draws=draws,
                hyper=hyper,
                hyper_samples=hyper_samples,
                seed=int(np.random.SeedSequence(seed, spawn_key=(i,)).generate_state(1)[0]),
                noise=None if noise is None else noise[:, :, a],
            )
            for a, i in enumerate(sigma.learned)
        }
        cache[key]["reused"] = 0
        cache[key]["corr"] = corr
    else:
        cache[key]["reused"] += 1
    return cache[key]


def target_correlation(sigma) -> Tensor | None:
    """``R (N, E, E)``: per cell, the correlation between the learned entries' targets ``T_kl = e_k e_l/dt`` (one
    transition's, Isserlis: ``Cov(T_kl, T_mn) = Σ_kmΣ_ln + Σ_knΣ_lm``, at the fitted Σ̂ of the cell centroid, projected
    onto the PSD cone), or None where every cross term vanishes (e.g. a diagonal Σ whose off-diagonal entries are
    structural zeros: entries then independent) or a single entry is learned. The entry GPs share the cells (they
    are fitted on the same aggregation)."""
    learned = sigma.learned
    if len(learned) < 2:
        return None
    ents = [sigma.entries[i] for i in learned]
    m0 = sigma.models[learned[0]]
    X = m0.x_low + m0._post.Z * m0.x_width
    for i in learned[1:]:
        mi = sigma.models[i]
        if mi._post.Z.shape != m0._post.Z.shape or not torch.allclose(mi.x_low + mi._post.Z * mi.x_width, X):
            raise ModelError(
                "band margin: the Σ entries' GPs are not fitted on the same cells; refit with fit_sigma"
            )
    S = sigma.matrix(X)
    vals, vecs = torch.linalg.eigh(0.5 * (S + S.transpose(-1, -2)))
    S = (vecs * vals.clamp_min(0.0).unsqueeze(-2)) @ vecs.transpose(-1, -2)
    V = torch.stack(
        [
            torch.stack([S[:, k, m] * S[:, l_, n_] + S[:, k, n_] * S[:, l_, m] for (m, n_) in ents], -1)
            for (k, l_) in ents
        ],
        -2,
    )  # (N, E, E)
    d = V.diagonal(dim1=-2, dim2=-1).clamp_min(1e-300).sqrt()
    R = V / (d.unsqueeze(-1) * d.unsqueeze(-2))
    off = R - torch.diag_embed(R.diagonal(dim1=-2, dim2=-1))
    if float(off.abs().max()) <= 1e-12:
        return None
    return R.clamp(-1.0, 1.0)


# ------------------------------------------------------------------------------------------------
# the margin
# ------------------------------------------------------------------------------------------------


def band_constant(T: Tensor, delta1: float) -> tuple[float, int]:
    """``(c, k)``: the k-th smallest of the S statistics ``T (S,)``, ``k = ⌈(1 − δ₁)(S + 1)⌉``."""
    S = int(T.shape[0])
    k = int(math.ceil((1.0 - delta1) * (S + 1) - 1e-9))
    if k > S:
        raise ConfigError(
            f"draws: got S = {S}, need S >= {int(math.ceil(1.0 / delta1)) - 1} for the band at delta_1 = "
            f"{delta1:.3g} (the rank argument needs k = ceil((1 - delta_1)(S + 1)) <= S)"
        )
    return float(torch.sort(T).values[k - 1]), k


def _statistic(e: Tensor, sd: Tensor) -> Tensor:
    """``T_s = max_g (−e_s(g))/σ(g)`` for ``e (S, G)``, ``sd (G,)`` (nodes with σ ≈ 0 left out; 0 when every
    node has σ = 0: a Δ̂ that no learned entry enters, e.g. Δ_h of an affine h, has nothing to band)."""
    keep = sd > 1e-9 * float(sd.max()) if sd.numel() else sd > 0
    if not bool(keep.any()):
        return torch.zeros(e.shape[0], dtype=torch.float64)
    return (-e[:, keep].double() / sd[keep]).amax(dim=1)


def _sigma_combination(model, pe: list, learned: list, bg: BandGrid, corr: Tensor | None = None):
    """``(sd (G,), e_plug (S, G), e_hyp (S, G) | None, jitter, w_const, w_abs (Q, E))`` of Δ_h for the barrier of
    the Σ-mode learner ``model`` from the per-entry draws ``pe``: ``e_h = Σ_e w_e e_e``, ``σ_h² = Σ_e w_e² σ_e²`` plus,
    where the entries' targets are correlated (``corr``, :func:`target_correlation`), the cross terms
    ``Σ_{e≠e'} w_e w_e' Σ_c A_e√D_e(g, c) R_ee'(c) A_e'√D_e'(g, c)`` of the noise parts."""
    w = model.weights(bg.nodes)[:, learned]  # (G, E_learned)
    var = sum((w[:, a] * p["sd"]) ** 2 for a, p in enumerate(pe))
    if corr is not None:
        for a in range(len(pe)):
            for b in range(len(pe)):
                if a != b:
                    cross = (pe[a]["loading"] * corr[:, a, b] * pe[b]["loading"]).sum(-1)
                    var = var + w[:, a] * w[:, b] * cross
    sd = var.clamp_min(0.0).sqrt()
    e_plug = sum(w[:, a].float() * p["plugin"] for a, p in enumerate(pe))
    use_hyper = all(p["hyper"] is not None for p in pe)
    e_hyp = sum(w[:, a].float() * p["hyper"] for a, p in enumerate(pe)) if use_hyper else None
    jit = sum(float(w[:, a].abs().max()) * p["jitter"] for a, p in enumerate(pe))
    wc = w[bg.corners]  # (Q, 2ⁿ, E)
    w_const = bool(((wc - wc[:, :1]).abs().max() <= 1e-9 * max(1.0, float(w.abs().max()))).item())
    return sd, e_plug, e_hyp, jit, w_const, wc.abs().amax(dim=1)


def band_margins(models, **kw) -> list[Margin]:
    """One ``band`` margin per barrier of one Σ model, with a common c: T_s is the max over the family, so a
    single event of probability ≥ 1 − δ covers every barrier (and a degree-2 barrier's ψ̂) at once. ``kw`` as
    :func:`band_margin`; the draws are computed once (cached on the Σ model)."""
    models = list(models)
    return [band_margin(m, family=models, **kw) for m in models]


def band_margin(
    model,
    *,
    grid: Tensor,
    domain,
    delta: float,
    epsilon: float = 0.0,
    bias_max: float = 0.0,
    seed: int = 0,
    draws: int | None = None,
    max_nodes: int | None = None,
    hyper: str = "laplace",
    hyper_samples: int | None = None,
    family=None,
) -> Margin:
    """The ``band`` margin of an exact GP (Δ-mode) or a Σ model's Δ̂_h (Σ-mode); see the module docstring.

    ``grid (P, n)``: a dense sample of C (its spacing sets how far the tabulated cells reach); ``domain``:
    the state box X (clips the cells); ``delta``: the failure probability, split per
    :data:`BAND_DELTA_SPLIT`; ``seed``: the draws' named ``SeedSequence`` children; ``hyper``: ``laplace``
    or ``none`` (the ML-II plug-in); ``family``: Σ-mode only, barriers of the same Σ model (``model`` among them
    or not) whose statistics enter T_s with ``model``'s, so that one event covers them all (see
    :func:`band_margins`). Returns a :class:`Margin` with a :class:`CellTable`.
    """
    from ..learners.gp import GPModel

    draws = BAND_DRAWS if draws is None else draws  # module defaults read at call time
    max_nodes = BAND_MAX_NODES if max_nodes is None else max_nodes
    hyper_samples = BAND_HYPER_SAMPLES if hyper_samples is None else hyper_samples
    if hyper not in ("laplace", "none"):
        raise ConfigError(f"band_hyper: got {hyper!r}, choose 'laplace' or 'none'")
    if not (isinstance(draws, int) and draws >= 1):
        raise ConfigError(f"draws: got {draws!r}, need an integer >= 1")
    sigma_mode = isinstance(model, SigmaDelta)
    gps = [model.sigma.models[i] for i in model.sigma.learned] if sigma_mode else [model]
    for g in gps:
        if not isinstance(g, GPModel):
            raise ModelError(
                f"band margin: needs exact GP models, got {type(g).__name__}; use margin='paper' (MLP) or refit "
                "with an exact GP (sparse=False)"
            )
    if not gps:
        raise ModelError("band margin: the Σ model has no learned entry (every entry is a structural zero)")
    d1 = BAND_DELTA_SPLIT["grid"] * delta
    d2 = BAND_DELTA_SPLIT["continuum"] * delta
    d3 = BAND_DELTA_SPLIT["jitter"] * delta
    ls = (
        torch.stack([torch.as_tensor(g.hyperparameters["lengthscale"], dtype=torch.float64) for g in gps])
        .min(0)
        .values
    )
    N = min(g.N for g in gps)
    widths = torch.stack([g.x_width for g in gps]).max(0).values
    data_spacing = float(torch.prod(widths) / N) ** (1.0 / widths.shape[0])
    bg = band_grid(grid, domain, ls, data_spacing, max_nodes=max_nodes)
    G, n = bg.nodes.shape
    if sigma_mode:
        parts = entry_draws(
            model.sigma, bg.nodes, draws=draws, hyper=hyper, hyper_samples=hyper_samples, seed=seed
        )
        reused = parts["reused"]
        learned = model.sigma.learned
        pe = [parts[i] for i in learned]
        sd, e_plug, e_hyp, jit, w_const, w_abs = _sigma_combination(model, pe, learned, bg, parts["corr"])
        use_hyper = e_hyp is not None
        hyper_info = {str(tuple(model.sigma.entries[i])): parts[i]["hyper_info"] for i in learned}
        others = [f for f in (family or ()) if f is not model]
        for f in others:
            if getattr(f, "sigma", None) is not model.sigma:
                raise ConfigError("family: every member must be a barrier of the same Σ model as `model`")
    else:
        if family and any(f is not model for f in family):
            raise ConfigError("family: a joint band over several barriers needs a Σ model (Σ-mode)")
        others = []
        reused = None
        p = _gp_draws(model, bg.nodes, draws=draws, hyper=hyper, hyper_samples=hyper_samples, seed=seed)
        pe, sd, e_plug, e_hyp, jit = [p], p["sd"], p["plugin"], p["hyper"], p["jitter"]
        use_hyper = e_hyp is not None
        w_const, w_abs = True, torch.ones(bg.corners.shape[0], 1, dtype=torch.float64)
        hyper_info = p["hyper_info"]
    T_plug = _statistic(e_plug, sd)
    T_hyp = _statistic(e_hyp, sd) if use_hyper else None
    # each member's statistics once per set of draws (cached beside them): a family of m barriers costs m, not m²
    member_T: dict = parts.setdefault("member_T", {}) if sigma_mode else {}
    member_T[id(model)] = (model, T_plug, T_hyp)
    for f in others:  # a family of barriers: the max over the family in T_s (one event for all of them)
        held = member_T.get(id(f))
        if (
            held is None or held[0] is not f
        ):  # (the strong reference in the cache keeps ids from being reused)
            sd_f, ep_f, eh_f, _, _, _ = _sigma_combination(f, pe, learned, bg, parts["corr"])
            held = (f, _statistic(ep_f, sd_f), _statistic(eh_f, sd_f) if use_hyper else None)
            member_T[id(f)] = held
        T_plug = torch.maximum(T_plug, held[1])
        if use_hyper:
            T_hyp = torch.maximum(T_hyp, held[2])
    c_plug, k = band_constant(T_plug, d1)
    c_hyp = band_constant(T_hyp, d1)[0] if use_hyper else None
    c = c_hyp if use_hyper else c_plug
    z_jit = _NORMAL.inv_cdf(1.0 - d3 / (2.0 * G))
    jit_term = jit * z_jit
    # continuum term per cell, per learned GP, in original units (Σ-mode: Σ_e max_Q|w_e| η_e,Q)
    Q = bg.corners.shape[0]
    eta = torch.zeros(Q, dtype=torch.float64)
    have_cont = all(p["d2"] is not None for p in pe)
    if have_cont:
        E = len(pe)
        z2 = _NORMAL.inv_cdf(1.0 - (d2 / 2.0) / (2.0 * n * G * E))
        z3 = _NORMAL.inv_cdf(1.0 - (d2 / 2.0) / (2.0 * n * Q * E))
        for a, p in enumerate(pe):
            hz = bg.step / p["x_width"]  # cell widths in the entry's normalised units (n,)
            d2max = p["d2"][bg.corners].amax(dim=1)  # (Q, n)
            sup_ii = z2 * d2max + 0.5 * float(hz.norm()) * z3 * p["d3"]
            eta += w_abs[:, a] * p["y_scale"] * (hz**2 / 8.0 * sup_ii).sum(-1)
    sd_corner = sd[bg.corners].amax(dim=1)
    cell_m = c * sd_corner + eta + jit_term + bias_max + epsilon
    full = math.prod(bg.shape)
    outside = float(cell_m.max())
    values = torch.full((full,), outside, dtype=torch.float64)
    values[bg.cells] = cell_m
    sd_cells = torch.full((full,), float("nan"), dtype=torch.float64)
    sd_cells[bg.cells] = sd_corner
    table = CellTable(low=bg.low, step=bg.step, shape=bg.shape, values=values, outside=outside, sd=sd_cells)
    claim = "continuum" if (have_cont and w_const) else "grid"
    why_grid = None
    if not have_cont:
        why_grid = "no continuum term for this kernel (RBF only): the claim holds on the grid nodes"
    elif not w_const:
        why_grid = "the barrier's Hessian varies over a cell: the continuum term treats it as constant; claim on grid"
    ratio = eta / (c * sd_corner).clamp_min(1e-300)
    if have_cont and float(ratio.median()) > ETA_DOMINATES:
        warnings.warn(
            f"band margin: the continuum term between grid nodes is {float(ratio.median()):.3g}x the posterior band "
            f"in the median cell (n = {n}, {Q} cells under max_nodes = {max_nodes}): the margin is set by the grid's "
            "coarseness, not by the data; use margin='lederer', or raise max_nodes (cost grows as nodes³)",
            MarginWarning,
            stacklevel=2,
        )
    breakdown = {
        "c": c,
        "c_plugin": c_plug,
        "c_hyper": c_hyp,
        "hyper": hyper if use_hyper else "none",
        "hyper_info": hyper_info,
        "draws": int(e_plug.shape[0]),
        "rank_k": k,
        "delta": delta,
        "delta_split": {"grid": d1, "continuum": d2, "jitter": d3},
        "grid_nodes": G,
        "cells": Q,
        "cells_per_dim": list(bg.shape),
        "step": bg.step.tolist(),
        "rule_step": bg.rule_step.tolist(),
        "sample_spacing": bg.sample_spacing,
        "jitter_term": jit_term,
        "eta_max": float(eta.max()),
        "eta_over_band_max": float(ratio.max()),
        "eta_over_band_median": float(ratio.median()),
        "cells_eta_over_band_gt_0.3": int((ratio > 0.3).sum()),
        "sd_max": float(sd.max()),
        "m_over_sd_min": float((cell_m / sd_corner.clamp_min(1e-300)).min()),
        "m_over_sd_median": float((cell_m / sd_corner.clamp_min(1e-300)).median()),
        "family_size": 1 + len(others),
        "estimator_bias": bias_max,
        "epsilon": epsilon,
        "total": outside,
        "claim": claim,
        "claim_text": (
            "uniform on C under the stated assumptions"
            if claim == "continuum"
            else "on the grid nodes only under the stated assumptions (" + (why_grid or "") + ")"
        ),
        "mode": "sigma" if sigma_mode else "delta",
        "draws_reused": reused,
        "assumptions": [
            "Delta (each Sigma entry) is a draw of the fitted GP prior; Gaussian noise with the stated variances; "
            "each input depends only on earlier data",
            "hyper-parameters: "
            + (
                "Laplace proposal over the log-hyper-parameters, importance-resampled (flat prior, truncated "
                "to the proposal's reach)"
                if use_hyper
                else "ML-II plug-in"
            ),
            "the margin grid samples C densely (every point of C within its spacing of a grid point)",
            "crude higher-order term: prior SD of the third derivative at a union quantile (a plug-in, not a sup)",
        ],
    }
    if sigma_mode:
        breakdown["hessian_constant_per_cell"] = w_const
    return Margin(
        kind=MarginKind.BAND,
        global_value=outside,
        breakdown=breakdown,
        heuristic=False,
        offset=float("nan"),
        sd_coefficient=float("nan"),
        model=model,
        table=table,
    )
