"""Tutorial "verifying a fitted model": run the empirical checks of the theory and read their verdicts.

    python examples/verify_model.py            # the same as: ddscbf-gp verify pendulum --check ... --quick

A check measures one claim of the theory (a statistic beside its bound) on a system with a simulator,
through the library's own pipeline (collect → estimate → fit → margin → filter). It is evidence only if
it can fail, so each one also runs *negative controls*: plausible planted defects (the margin ÷ 30 or 0,
the paper estimator declared unbiased, SEs ÷ 10, the plain CBF …) judged by the same rule, which must
fail. The verdict: **fail** when the real thing fails; **pass** only when it passes and every control
fails; **inconclusive** otherwise — a control that holds means the check cannot tell the defect from the
real thing under these settings, and a failed hypothesis gate means the theorem does not apply.

Your own system: give the checks an experiment whose ``system`` is your ``file.py:factory`` (with its b,
i.e. a simulator), e.g. ``ddscbf-gp verify my_experiment.toml --quick``.
"""

from __future__ import annotations

from ddscbf_gp.experiments import load_experiment
from verification import CheckResult, Context, Control, run_checks


def verdict_rule() -> dict[str, str]:
    """The verdict of the same passing check with controls that fail, with one that holds, and with none."""
    caught = (Control("margin / 30", passed=False, statistic=2.0, bound=1.0),)
    held = (Control("margin / 30", passed=True, statistic=0.5, bound=1.0),)
    out = {}
    for label, controls in (("every control fails", caught), ("a control holds", held), ("no control", ())):
        r = CheckResult("demo", statistic=0.4, bound=1.0, passed=True, negative_controls=controls)
        out[label] = r.verdict
        print(f"{label:>20}: verdict {r.verdict}{f' ({r.reason})' if r.reason else ''}")
    return out


def main(
    *,
    checks: tuple[str, ...] = ("estimator_bias", "sup_error_vs_sigma"),
    points: int = 100,
    draws: int = 5_000,
    seed: int = 0,
) -> dict[str, str]:
    exp = load_experiment("pendulum").with_overrides(**{"data.points": points, "data.draws": draws})
    ctx = Context.build(exp, quick=True, seed=seed)  # quick: the test-suite sizes
    verdicts = {}
    for r in run_checks(list(checks), context=ctx):
        print(f"{r.name}: statistic {r.statistic:.4g} vs bound {r.bound:.4g} → passed {r.passed}")
        for c in r.negative_controls:
            print(f"    control {c.name!r}: {'held (bad)' if c.passed else 'failed (good)'}")
        print(f"    verdict: {r.verdict}{f' — {r.reason}' if r.reason else ''}")
        verdicts[r.name] = r.verdict
    verdict_rule()
    return verdicts


if __name__ == "__main__":
    main()
