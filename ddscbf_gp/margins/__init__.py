r"""Robustness margins σ + ε of Proposition 1: how much the learned Δ̂ = μ may be wrong on C.

Five kinds (DESIGN.md §3):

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
``band``
    A posterior-sampled simultaneous one-sided band (:mod:`.band`): ``c`` from S posterior error draws on
    a tensor grid of C by the exact Monte-Carlo rank argument, a continuum term between grid points, the
    jitter's effect, hyper-parameter uncertainty through a Laplace mixture; stored as a per-cell table
    ``m(x) = c·max_corners σ + η_Q (+ ε)`` looked up at run time. One-sided: it bounds ``μ − Δ`` (what the
    filter needs), with probability ≥ 1 − δ at every point of C under the assumptions in :mod:`.band`.
    Exact GPs (Δ-mode) and Σ models (one band on Δ_h, draws shared by every barrier).
``beta``
    ``β·s(x)`` (+ ε): a pointwise one-sided posterior band, no uniform or closed-loop guarantee; ``heuristic=True``.
``none``
    ``0`` (+ ε).

Every margin is non-negative. The global value is the sup over the grid of C (Proposition 1's
constant); ``Margin.pointwise(x)`` gives m(x) for the relaxed safety condition.

Where the parts live: the :class:`Margin` type and shared grid helpers in :mod:`.core`; the dispatch
:func:`compute_margin` and :func:`evaluate` in :mod:`.compute`; the kinds in :mod:`.paper`, :mod:`.lederer`
(with the kernel constants and the GP's Thm 3.1 terms) and :mod:`.heuristic` (``beta``, ``none``), :mod:`.band`; the Σ
model's union bound in :mod:`.sigma`; saving and loading a margin in :mod:`.serialise`.
"""

from __future__ import annotations

from .band import CellTable, band_margin
from .compute import compute_margin, evaluate
from .core import (
    AUTO,
    Margin,
    MarginKind,
    check_margin_options,
    fill_distance,
    max_grad_norm,
    resolve_margin_kind,
)
from .lederer import derivative_kernel_constants, gp_sample_lipschitz, kernel_lipschitz, log_covering_number
from .serialise import margin_from_state, margin_state

__all__ = [
    "MarginKind",
    "Margin",
    "compute_margin",
    "AUTO",
    "check_margin_options",
    "resolve_margin_kind",
    "evaluate",
    "kernel_lipschitz",
    "derivative_kernel_constants",
    "gp_sample_lipschitz",
    "log_covering_number",
    "fill_distance",
    "max_grad_norm",
    "margin_state",
    "margin_from_state",
    "CellTable",
    "band_margin",
]
