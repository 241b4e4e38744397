"""Shared table and number formatting of the report (the test re-implements ``fmt``, ``cell``, ``lookup`` and
``results_name`` to check the tables against results/*.json)."""

from __future__ import annotations

from .. import figures

METHOD_ORDER = ("scbf", "ddscbf-nn", "ddscbf-gp", "cbf")
LABELS = figures.METHOD_LABELS
ESTIMATORS = ("paper", "drift_shifted", "quadratic_variation")


def fmt(value, kind: str) -> str:
    if value is None:
        return "–"
    if kind == "pct":
        return f"{100 * value:.1f}%"
    if kind == "ci":
        return f"[{100 * value[0]:.1f}, {100 * value[1]:.1f}]"
    if kind == "pp":
        return f"{100 * value[0]:+.1f} pp [{100 * value[1]:+.1f}, {100 * value[2]:+.1f}]"
    if kind == "paper":
        return f"{value:g}%"
    if kind == "int":
        return str(int(value))
    if kind == "g3":
        return f"{value:.3g}"
    if kind == "g6":
        return f"{value:.6g}"
    if kind == "e2":
        return f"{value:.2e}"
    if kind == "s":
        return f"{value:.1f} s"
    raise ValueError(kind)


def cell(results: str, payload: dict, path: str, kind: str) -> dict:
    """A table cell showing ``payload[path]`` (dotted; list indices allowed) formatted as ``kind``."""
    return {"text": fmt(lookup(payload, path), kind), "src": [results, path, kind]}


def lookup(obj, path: str):
    for part in path.split("."):
        if obj is None:
            return None
        obj = obj[int(part)] if isinstance(obj, list) else obj.get(part)
    return obj


def results_name(stage: str, uid: str) -> str:
    return f"{stage}-{uid}.json"


def pct(v) -> str:
    return fmt(v, "pct")


def pp1(v) -> str:
    return f"{100 * v:+.1f} pp"


def box(b: dict) -> str:
    return " × ".join(f"[{lo:g}, {hi:g}]" for lo, hi in zip(b["low"], b["high"], strict=True))


def x0_text(e: dict) -> str:
    x0 = e["x0"]
    if x0["kind"] == "uniform":
        return f"uniform in {{h ≥ {x0['h_min']:g}}} ∩ X"
    return (
        f"uniform in C ∩ X among the states from which the noise-free nominal controller alone leaves C within "
        f"{x0['horizon'] or e['horizon']:g} s"
    )


#: What each margin's numbers may be read as, written beside its name wherever one of them appears.
MARGIN_GUARANTEE = {
    "beta": "β·sd: a pointwise one-sided posterior band, no uniform or closed-loop guarantee",
    "lederer": "lederer: uniform on C at 1 − δ if Δ (each Σ entry) is a sample of the fitted GP prior",
    "lederer-patched": "lederer-patched: uniform on C at 1 − δ if Δ (each Σ entry) is a sample of the fitted GP prior",
    "band": "band: one-sided (Δ̂ − Δ ≤ m) simultaneously on C at 1 − δ if Δ (each Σ entry) is a sample of the GP "
    "prior, hyper-parameters integrated (Laplace, importance-resampled); grid plus continuum term",
    "paper": "paper: the paper's σ construction",
    "none": "none: no margin",
}


def margin_label(name: str) -> str:
    """``name`` with what its numbers guarantee (:data:`MARGIN_GUARANTEE`; an unknown name as it is)."""
    return MARGIN_GUARANTEE.get(name, name)
