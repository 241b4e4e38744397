"""Sentences the report writes from results: check verdicts, the verification summary, coverage clauses and
the learner × estimator 2×2."""

from __future__ import annotations

from .format import cell, fmt


def verdict_of(check: dict) -> str:
    """pass / fail / inconclusive from a check's JSON (``verdict``, else derived from its fields)."""
    if "verdict" in check:
        return check["verdict"]
    if not check["passed"]:
        return "fail"
    return "pass" if check.get("conclusive") else "inconclusive"


def check_sentence(check: dict) -> str:
    """What a check's numbers say, in one or two sentences generated from them."""
    ctrls = check.get("negative_controls", [])
    n_fail = sum(not x["passed"] for x in ctrls)
    v = verdict_of(check)
    text = (
        f"Statistic {fmt(check['statistic'], 'g6')} against bound {fmt(check['bound'], 'g6')}: the real thing "
        f"{'passes' if check['passed'] else 'fails'}; {n_fail} of {len(ctrls)} negative controls fail. Verdict: {v}."
    )
    if v == "inconclusive" and check.get("reason"):
        text += f" Why: {check['reason']}."
    return text


def verification_summary(checks: list[tuple[dict, str]]) -> str:
    """The summary line: counts of pass / fail / inconclusive, and what failed or was inconclusive."""
    by = {"pass": [], "fail": [], "inconclusive": []}
    for c, exp in checks:
        by[verdict_of(c)].append(f"{c['name']} ({exp})")
    text = f"Of {len(checks)} check runs: {len(by['pass'])} pass, {len(by['fail'])} fail, {len(by['inconclusive'])} inconclusive."
    if by["fail"]:
        text += f" Failed: {', '.join(by['fail'])}."
    if by["inconclusive"]:
        text += f" Inconclusive: {', '.join(by['inconclusive'])}."
    return text


def coverage_clause(coverage: float, margin_kind: str) -> str:
    """The reading of a biased-data margin's coverage, from the number (no stale text)."""
    if coverage >= 1.0:
        return f": the {margin_kind} margin adds the estimator's bias (its sup over C), so it covers every grid point"
    return (
        f": {100 * (1 - coverage):.1f}% of C lies outside the {margin_kind} margin, so that part of the estimator's "
        "error is not covered"
    )


def two_by_two(uid: str, pinned: tuple[str, dict], estimators: tuple[str, dict]) -> list[list]:
    """The learner × estimator rows of one system. The pinned unit trains the GP on QV data and the MLP on
    paper data (the paper's method); the ``estimators`` unit swaps both (GP on paper, MLP on QV)."""
    rows = []
    for learner, m in (("MLP", "ddscbf-nn"), ("GP", "ddscbf-gp")):
        paper_src = pinned if m == "ddscbf-nn" else estimators
        qv_src = estimators if m == "ddscbf-nn" else pinned
        rows.append(
            [uid, learner]
            + [
                x
                for res, u in (paper_src, qv_src)
                for x in (
                    cell(res, u, f"summary.methods.{m}.safe_rate", "pct"),
                    cell(res, u, f"summary.methods.{m}.diff_vs_scbf", "pp"),
                    cell(res, u, f"behaviour.{m}.intervention", "g3"),
                )
            ]
        )
    return rows
