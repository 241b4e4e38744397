"""The data-efficiency study (a Dask sweep): errors and margins against the data size."""

from __future__ import annotations

from typing import TYPE_CHECKING

from .format import margin_label, pct

if TYPE_CHECKING:
    from .report import Report


def data_efficiency(rep: Report) -> None:
    """The data-efficiency study of ``make study`` (a ``ddscbf-gp sweep`` folder), if it has been run."""
    from ..studies import data_efficiency as study

    st = rep.d.get("study") or {}
    summ = st.get("summary")
    if not summ or not summ["rows"]:
        rep.section(
            "Data efficiency",
            [
                {
                    "kind": "p",
                    "text": (
                        "Not built here: the study is a Dask sweep of its own (`make study`, or `make study STUDY=quick` for the "
                        "reduced grid; resumable, and `SCHEDULER=tcp://host:8786` runs it on a cluster). Its results are read from "
                        f"`{st.get('folder', 'reports/out/study')}` by the next `make report`."
                    ),
                }
            ],
        )
        return
    rows = [
        [
            r["group"]["experiment"],
            f"×{r['group']['noise_scale']:g}",
            "QV" if r["group"]["data.estimator"] == "quadratic_variation" else r["group"]["data.estimator"],
            margin_label(r["group"]["gp.margin"]),
            str(r["N"]),
            str(r["n"]),
            f"{r['budget']:.0e}",
            str(r["seeds"]),
            str(r["K"]),
            pct(r["scbf"]),
            pct(r["ddscbf_gp"]),
            f"{100 * r['gap']:+.1f} [{100 * r['lo']:+.1f}, {100 * r['hi']:+.1f}]",
        ]
        for r in summ["rows"]
    ]
    top = max(r["budget"] for r in summ["rows"])  # the largest budget of this sweep
    best = [
        [
            b["group"]["experiment"],
            f"×{b['group']['noise_scale']:g}",
            "QV" if b["group"]["data.estimator"] == "quadratic_variation" else b["group"]["data.estimator"],
            margin_label(b["group"]["gp.margin"]),
            f"none ≤ {top:.0e}" if b["within_1pp"] is None else f"{b['within_1pp']:.0e}",
            f"none ≤ {top:.0e}" if b["within_3pp"] is None else f"{b['within_3pp']:.0e}",
        ]
        for b in summ["budgets"]
    ]
    seeds = sorted({r["seeds"] for r in summ["rows"]})
    reduced = (
        "This is the reduced sweep that `make report` computes within its budget (reports/sweeps/"
        f"{st['name']}.toml: one system, noise, estimator and margin, K = {rows[0][8]} trajectories per method, "
        f"{'/'.join(map(str, seeds))} seeds per budget); the full study (both systems, noise ×1 and ×10, both estimators and margins, 9 budgets, "
        "5 seeds) is `make study` (resumable, or `make study STUDY=quick`), whose results the next `make report` "
        f"reads from `{st.get('folder', 'reports/out/study')}` in place of this one. "
        if st.get("reduced")
        else ""
    )
    blocks = [
        {
            "kind": "p",
            "text": reduced
            + (
                f"Sweep `{st['name']}` ({st['results']} of {st['tasks']} points finished, code {st['code']}): the safe-rate gap "
                "DDSCBF-GP − SCBF against the number of one-step transitions N·n (the paper uses 10⁷). Each seed draws its own "
                f"data, GP and Monte Carlo on common random numbers; the interval is a 95% Student-t interval over the {seeds} "
                "seeds of the per-seed paired gaps. 'Within x pp' = the whole interval inside ±x pp (equivalence; a large "
                "positive gap is conservatism, not a match)."
            ),
        },
        rep.figure(
            "data_efficiency",
            study.figure(summ),
            "DDSCBF-GP − SCBF (pp) against N·n, the better N/n split per budget, 95% t-intervals over seeds.",
        ),
        {
            "kind": "table",
            "id": "table-data-efficiency-budget",
            "caption": "Smallest budget N·n within 1 pp and 3 pp of SCBF",
            "header": ["system", "noise", "estimator", "margin", "within 1 pp", "within 3 pp"],
            "rows": best,
        },
        {
            "kind": "table",
            "id": "table-data-efficiency",
            "caption": "Data efficiency: every grid point (means over seeds)",
            "header": [
                "system",
                "noise",
                "estimator",
                "margin",
                "N",
                "n",
                "N·n",
                "seeds",
                "K",
                "SCBF",
                "DDSCBF-GP",
                "gap pp [95% CI]",
            ],
            "rows": rows,
        },
    ]
    rep.section("Data efficiency", blocks)
