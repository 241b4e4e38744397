"""The data-efficiency study (``make study``): DDSCBF-GP's safe-rate gap to the oracle SCBF against
the number of transitions N·n, summarised from the results of a ``ddscbf-gp sweep`` folder.

Statistics. The unit of replication is the seed: every seed draws its own data, fits its own GP and
runs K trajectories on common random numbers for both methods, so its paired gap
``d_s = rate(ddscbf-gp) − rate(scbf)`` is one draw of the gap over data realisations. Per (system,
noise, estimator, margin, N, n) the table gives the mean of the d_s and a 95% Student-t interval over
the seeds (the within-seed Wilson/paired intervals are narrower: they ignore the data's randomness).
"Within x pp of SCBF" is two-sided equivalence at margin x: the whole interval lies in [−x, +x] pp. A
large positive gap (DDSCBF-GP much safer than the oracle, e.g. through a wide margin or a biased
estimator) is conservatism, not a match, and does not count.
"""

from __future__ import annotations

import math
from collections import defaultdict
from pathlib import Path

import numpy as np
from scipy import stats as sps

GROUP = ("experiment", "noise_scale", "data.estimator", "gp.margin")


def _value(r: dict, key: str):
    if key == "experiment":
        return r["experiment"]
    if key in r["point"]:
        return r["point"][key]
    sec, _, name = key.partition(".")
    return r["config"][sec][name] if name else r["config"][key]


def summarise(results: list[dict]) -> dict:
    """``{"rows": [...], "budgets": [...]}``: per group and (N, n) the seeds' mean gap and t-interval,
    per group the smallest budget within 1 and 3 pp (None when no budget is)."""
    cells: dict[tuple, list] = defaultdict(list)
    for r in results:
        out = r["outputs"]
        if "methods.scbf" not in out or "methods.ddscbf-gp" not in out:
            continue
        g = tuple(_value(r, k) for k in GROUP)
        N, n = r["config"]["data"]["points"], r["config"]["data"]["draws"]
        gap = out["methods.ddscbf-gp"]["safe_rate"] - out["methods.scbf"]["safe_rate"]
        cells[(g, N, n)].append(
            (
                gap,
                out["methods.scbf"]["safe_rate"],
                out["methods.ddscbf-gp"]["safe_rate"],
                out["methods.scbf"]["trajectories"],
            )
        )
    rows = []
    for (g, N, n), vals in sorted(cells.items(), key=lambda kv: (kv[0][0], kv[0][1] * kv[0][2], kv[0][1])):
        gaps = np.array([v[0] for v in vals])
        S = len(gaps)
        mean = float(gaps.mean())
        half = float(sps.t.ppf(0.975, S - 1) * gaps.std(ddof=1) / math.sqrt(S)) if S > 1 else float("nan")
        rows.append(
            {
                "group": dict(zip(GROUP, g, strict=True)),
                "N": N,
                "n": n,
                "budget": N * n,
                "seeds": S,
                "K": vals[0][3],
                "scbf": float(np.mean([v[1] for v in vals])),
                "ddscbf_gp": float(np.mean([v[2] for v in vals])),
                "gap": mean,
                "lo": mean - half,
                "hi": mean + half,
            }
        )
    budgets = []
    for g in sorted({tuple(r["group"].values()) for r in rows}):
        mine = [r for r in rows if tuple(r["group"].values()) == g]
        entry = {"group": dict(zip(GROUP, g, strict=True))}
        for x in (1, 3):
            ok = [r["budget"] for r in mine if r["seeds"] > 1 and r["lo"] >= -x / 100 and r["hi"] <= x / 100]
            entry[f"within_{x}pp"] = min(ok) if ok else None
        budgets.append(entry)
    return {"rows": rows, "budgets": budgets}


def load(study_dir: Path) -> list[dict]:
    from ddscbf_gp.sweeps import load_results

    return load_results(study_dir) if (Path(study_dir) / "sweep.json").is_file() else []


def figure(summary: dict) -> bytes:
    """Gap to SCBF (pp) against N·n, one panel per (system, noise), one line per (estimator, margin)."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = sorted({(r["group"]["experiment"], r["group"]["noise_scale"]) for r in summary["rows"]})
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.4), squeeze=False)
    for ax, (exp, noise) in zip(axes[0], panels, strict=True):
        lines = defaultdict(list)
        for r in summary["rows"]:
            if (r["group"]["experiment"], r["group"]["noise_scale"]) == (exp, noise):
                lines[(r["group"]["data.estimator"], r["group"]["gp.margin"])].append(r)
        for (est, margin), rs in sorted(lines.items()):
            by_budget = defaultdict(list)
            for r in rs:
                by_budget[r["budget"]].append(r)
            xs = sorted(by_budget)
            best = [max(by_budget[b], key=lambda r: r["gap"]) for b in xs]  # the better N/n split per budget
            y = np.array([100 * r["gap"] for r in best])
            lo = np.array([100 * r["lo"] for r in best])
            hi = np.array([100 * r["hi"] for r in best])
            ax.errorbar(
                xs,
                y,
                yerr=[y - lo, hi - y],
                marker="o",
                ms=3,
                capsize=2,
                label=f"{'QV' if est == 'quadratic_variation' else est}, {margin}",
                ls="-" if margin == "lederer" else "--",
            )
        for x in (-1, -3):
            ax.axhline(x, color="0.6", lw=0.7, ls=":")
        ax.axhline(0, color="k", lw=0.7)
        ax.set_xscale("log")
        ax.set_xlabel("transitions N·n")
        ax.set_title(f"{exp} · noise ×{noise:g}", fontsize=9)
    axes[0][0].set_ylabel("DDSCBF-GP − SCBF (pp)")
    axes[0][-1].legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, metadata={"Software": None})
    plt.close(fig)
    return buf.getvalue()
