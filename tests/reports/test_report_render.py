"""The report's verification wording and the learner × estimator mapping, from synthetic payloads (fast)."""

from reports.sections import check_sentence, coverage_clause, two_by_two, verdict_of, verification_summary


def _payload(rates: dict) -> dict:
    return {
        "summary": {
            "methods": {
                m: {"safe_rate": r, "diff_vs_scbf": [r - 0.5, r - 0.6, r - 0.4]} for m, r in rates.items()
            }
        },
        "behaviour": {m: {"intervention": 10 * r} for m, r in rates.items()},
    }


def test_two_by_two_mapping():
    """MLP×paper and GP×QV come from the pinned unit (the paper's MLP on paper data, the GP on QV data);
    MLP×QV and GP×paper from the estimators unit, which swaps both."""
    pinned = ("pinned.json", _payload({"ddscbf-nn": 0.11, "ddscbf-gp": 0.44}))
    swapped = ("estimators.json", _payload({"ddscbf-nn": 0.22, "ddscbf-gp": 0.33}))
    rows = two_by_two("sys", pinned, swapped)
    cells = {
        (r[1], est): (r[2 + 3 * i]["text"], r[2 + 3 * i]["src"][0])
        for r in rows
        for i, est in enumerate(("paper", "QV"))
    }
    assert cells == {
        ("MLP", "paper"): ("11.0%", "pinned.json"),
        ("MLP", "QV"): ("22.0%", "estimators.json"),
        ("GP", "paper"): ("33.0%", "estimators.json"),
        ("GP", "QV"): ("44.0%", "pinned.json"),
    }
    assert rows[0][4]["text"] == "1.1" and rows[1][7]["text"] == "4.4"  # |u − u_nom| follows the same cells


def test_verification_wording_from_numbers():
    ok = {
        "name": "a",
        "statistic": 0.1,
        "bound": 1.0,
        "passed": True,
        "conclusive": True,
        "verdict": "pass",
        "reason": "",
        "negative_controls": [{"name": "c", "passed": False}],
    }
    inc = {
        **ok,
        "name": "b",
        "conclusive": False,
        "verdict": "inconclusive",
        "reason": "control c holds",
        "negative_controls": [{"name": "c", "passed": True}],
    }
    bad = {**ok, "name": "d", "passed": False, "verdict": "fail"}
    assert [verdict_of(c) for c in (ok, inc, bad)] == ["pass", "inconclusive", "fail"]
    assert verdict_of({k: v for k, v in inc.items() if k != "verdict"}) == "inconclusive"
    s = verification_summary([(ok, "p"), (inc, "p"), (bad, "q")])
    assert (
        s.startswith("Of 3 check runs: 1 pass, 1 fail, 1 inconclusive.")
        and "Failed: d (q)." in s
        and "Inconclusive: b (p)." in s
    )
    assert "1 of 1 negative controls fail. Verdict: pass." in check_sentence(ok)
    assert "0 of 1 negative controls fail" in check_sentence(
        inc
    ) and "Why: control c holds." in check_sentence(inc)
    assert "covers every grid point" in coverage_clause(1.0, "lederer")
    assert "2.5% of C lies outside the lederer margin" in coverage_clause(0.975, "lederer")
