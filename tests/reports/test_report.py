"""`python -m reports.build --size quick`: every section, table and figure is there, the HTML is
self-contained, Tables I–II show the numbers of results/*.json, and a second build reuses the cache."""

from __future__ import annotations

import base64
import json
import subprocess
import sys
import time
from html.parser import HTMLParser
from pathlib import Path

import pytest

from reports.build import SIZES

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]
SECTIONS = (
    "Set-up",
    "Figures 1 and 2",
    "Figure 3",
    "Tables I and II",
    "Noise sweep",
    "Data efficiency",
    "Trajectory logs and Σ models",
    "Several barriers: obstacles",
    "Unknown drift: pendulum-mismatch",
    "Estimators",
    "Verification",
    "Timings",
)
TABLES = (
    "table-settings",
    "table-1",
    "table-2",
    "table-sweep",
    "table-data-efficiency",
    "table-data-efficiency-budget",
    "table-estimators",
    "table-estimator-effect",
    "table-2x2",
    "table-logs",
    "table-logs-price-pendulum",
    "table-logs-second-barrier",
    "table-verification",
    "table-synthetic-coverage",
    "table-obstacles",
    "table-obstacles-constraints",
    "table-mismatch",
    "table-mismatch-margins",
    "table-stage-times",
    "table-unit-times",
    "table-environment",
)
FIGURES = (
    "fig1_pendulum_learning",
    "fig2_polynomial-s010_learning",
    "fig3_phase_portraits",
    "noise_sweep",
    "data_efficiency",
    "logs_margin_density",
    "obstacles_portrait",
    "mismatch_drift",
)
CHECKS = (
    "lln_l1",
    "estimator_bias",
    "estimator_l1",
    "gp_coverage",
    "sigma_coverage",
    "sup_error_vs_sigma",
    "prob_bound_strict",
    "prob_bound_finite",
    "degree2_bound",
)
#: checks that run only on one experiment (reports/build.py CHECK_EXPERIMENTS), beside CHECKS on both VERIFY systems
ONLY_ON = {("drift_coverage", "pendulum-mismatch"), ("drift_coverage", "pendulum-mismatch-noisy")}
#: checks on synthetic truths (reports/build.py QUICK_CHECKS): a row of the table and their own table, no figure
SYNTHETIC = ("band_coverage",)
QUICK_SKIP = set(SIZES["quick"]["verify_skip"])  # (system, check) pairs the quick build leaves out
MISMATCH_UNITS = ("pendulum-mismatch", "pendulum-mismatch-logs")  # the units of the mismatch stage
PNG = b"\x89PNG\r\n\x1a\n"


def build(out: Path) -> float:
    t = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-m", "reports.build", "--size", "quick", "--out", str(out)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=2400,  # ~10 min of CPU on 2 cores beside the other test worker; a hang still ends the test
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    return time.perf_counter() - t


class Page(HTMLParser):
    """The headings, images and tables (rows of (attrs, text) cells) of the report."""

    def __init__(self) -> None:
        super().__init__()
        self.h2, self.imgs, self.figures, self.tables = [], [], [], {}
        self._table = self._cell = self._h2 = None

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "h2":
            self._h2 = ""
        elif tag == "img":
            self.imgs.append(a)
        elif tag == "figure":
            self.figures.append(a.get("id", ""))
        elif tag == "table":
            self._table = self.tables.setdefault(a.get("id"), [])
        elif tag == "tr" and self._table is not None:
            self._table.append([])
        elif tag in ("td", "th") and self._table is not None:
            self._cell = [a, ""]

    def handle_endtag(self, tag):
        if tag == "h2":
            self.h2.append(self._h2)
            self._h2 = None
        elif tag == "table":
            self._table = None
        elif tag in ("td", "th") and self._cell is not None:
            self._table[-1].append(tuple(self._cell))
            self._cell = None

    def handle_data(self, data):
        if self._h2 is not None:
            self._h2 += data
        if self._cell is not None:
            self._cell[1] += data


def fmt(value, kind: str) -> str:
    """The report's number formats, written out independently of reports.sections."""
    if value is None:
        return "–"
    return {
        "pct": lambda v: f"{100 * v:.1f}%",
        "ci": lambda v: f"[{100 * v[0]:.1f}, {100 * v[1]:.1f}]",
        "pp": lambda v: f"{100 * v[0]:+.1f} pp [{100 * v[1]:+.1f}, {100 * v[2]:+.1f}]",
        "paper": lambda v: f"{v:g}%",
        "int": lambda v: str(int(v)),
        "g3": lambda v: f"{v:.3g}",
    }[kind](value)


def lookup(obj, path: str):
    for part in path.split("."):
        obj = obj[int(part)] if isinstance(obj, list) else obj[part]
    return obj


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    seconds = build(out)
    html = (out / "report.html").read_text()
    page = Page()
    page.feed(html)
    return {"out": out, "seconds": seconds, "html": html, "md": (out / "report.md").read_text(), "page": page}


def test_build_log_records_its_wall_time_and_the_dask_path(report):
    """The build's time is a measurement in build.json (never a timed assertion: machines are shared)."""
    log = json.loads((report["out"] / "build.json").read_text())
    assert log["wall_seconds"] > 0 and log["jobs"] >= 1 and not log["errors"]
    # per unit: wall and CPU seconds and its place on its worker's timeline; per stage: totals; the critical path
    for key, u in log["units"].items():
        assert u["status"] == "computed" and u["wall_seconds"] > 0 and u["cpu_seconds"] > 0, (key, u)
        assert 0 <= u["start"] <= u["end"] <= log["wall_seconds"] and u["worker"], (key, u)
    assert set(log["stage_times"]) == {k.split("/")[0] for k in log["units"]}
    for st in log["stage_times"].values():
        assert st["computed"] == st["units"] and st["compute_seconds"] > 0 and st["cpu_seconds"] > 0
    cp = log["critical_path"]
    assert cp["chain"] and set(cp["chain"]) <= set(log["units"])
    assert cp["lower_bound_seconds"] >= cp["longest_unit_seconds"] > 0
    assert cp["total_compute_seconds"] == pytest.approx(sum(u["wall_seconds"] for u in log["units"].values()))


def test_every_section_in_order(report):
    h2 = report["page"].h2
    assert len(h2) == len(SECTIONS), h2
    for i, (got, want) in enumerate(zip(h2, SECTIONS, strict=True), start=1):
        assert got.startswith(f"{i}. {want}"), (i, got)
        assert f"## {got}" in report["md"]


def test_every_table_present_and_filled(report):
    tables = report["page"].tables
    for tid in TABLES:
        assert tid in tables, f"missing table {tid}"
        assert len(tables[tid]) >= 2, f"table {tid} has no rows"
    assert len(tables["table-verification"]) == 1 + 2 * len(CHECKS) - len(QUICK_SKIP) + len(ONLY_ON) + len(
        SYNTHETIC
    )
    synthetic = [[t for _, t in r] for r in tables["table-verification"][1:] if r[0][1] in SYNTHETIC]
    assert [r[1] for r in synthetic] == ["synthetic GP truths"]


@pytest.mark.statistical
def test_synthetic_coverage_table(report):
    """The band's simultaneous coverage on synthetic truth (band_coverage at --quick size, seed 0): per known-prior
    setting R = 1 000 batched replicates on a lattice 4× finer than the band's grid; the band passes the rule
    δ + 2·SE and every planted defect exceeds it.

    False-failure probability: the band fails the rule (> 63 of 1 000) with probability ≈ 2.9 % per setting at a
    true violation rate of exactly δ = 0.05 (exact binomial, ``false_failure``); its construction (δ split,
    max-corner σ, continuum term) puts the rate below δ, where this is far smaller. The controls were measured at
    ≈ 0.07–0.11 (c ÷ 1.15), 0.13–0.18 (ℓ × 0.9) and ≈ 1 (the others) against a bound of 0.064."""
    from verification.checks.band_coverage import false_failure

    assert false_failure(0.05, 1000) < 0.03
    header, *rows = report["page"].tables["table-synthetic-coverage"]
    assert len(rows) == 3  # two known-prior settings and the ML-II row
    for r in rows[:2]:
        cells = [t for _, t in r]
        bound = float(cells[7])
        assert cells[1] == "1000" and float(cells[2]) <= bound, cells
        assert all(float(v) > bound for v in cells[3:7]), cells


def test_images_are_embedded_pngs(report):
    page, out = report["page"], report["out"]
    assert len(page.imgs) == len(FIGURES) + 2 * len(CHECKS) - len(QUICK_SKIP) + len(ONLY_ON)
    for img in page.imgs:
        src = img.get("src", "")
        assert src.startswith("data:image/png;base64,"), src[:60]
        assert base64.b64decode(src.split(",", 1)[1], validate=True).startswith(PNG)
    names = {f.removeprefix("fig-") for f in page.figures}
    want = set(FIGURES) | {
        f"verify_{e}_{c}" for e in ("pendulum", "polynomial-s010") for c in CHECKS if (e, c) not in QUICK_SKIP
    }
    want |= {f"verify_{e}_{c}" for c, e in ONLY_ON}
    assert names == want
    for name in want:
        assert (out / "figures" / f"{name}.png").read_bytes().startswith(PNG)
        assert f"(figures/{name}.png)" in report["md"]
    assert "http://" not in report["html"] and "https://" not in report["html"], (
        "the report must not load anything"
    )


def test_tables_one_and_two_match_results_json(report):
    out, tables = report["out"], report["page"].tables
    checked = set()
    for tid in ("table-1", "table-2"):
        header, *rows = tables[tid]
        for row in rows:
            for attrs, text in row[1:]:
                if "data-src" not in attrs:
                    assert text == "–", f"{tid}: a number without a source: {text!r}"
                    continue
                file, path = attrs["data-src"].split("#")
                data = json.loads((out / "results" / file).read_text())
                assert text == fmt(lookup(data, path), attrs["data-fmt"]), (tid, file, path, text)
                checked.add((file, path))
    for exp in ("pendulum", "polynomial-s010", "polynomial-s015"):
        for m in ("cbf", "scbf", "ddscbf-nn", "ddscbf-gp"):
            for field in ("safe_rate", "ci95", "diff_vs_scbf"):
                assert (f"pinned-{exp}.json", f"summary.methods.{m}.{field}") in checked
        data = json.loads((out / "results" / f"pinned-{exp}.json").read_text())
        assert data["summary"]["methods"]["scbf"]["trajectories"] == 100  # the quick size


def test_obstacles_table_matches_results_json(report):
    """Every number of the obstacles table is the one in results/obstacles-obstacles.json (all four methods)."""
    out, tables = report["out"], report["page"].tables
    header, *rows = tables["table-obstacles"]
    assert len(rows) == 4
    seen = set()
    for row in rows:
        for attrs, text in row[1:]:
            if "data-src" in attrs:
                file, path = attrs["data-src"].split("#")
                assert file == "obstacles-obstacles.json"
                data = json.loads((out / "results" / file).read_text())
                assert text == fmt(lookup(data, path), attrs["data-fmt"]), (file, path, text)
                seen.add(path)
    for m in ("cbf", "scbf", "ddscbf-nn", "ddscbf-gp"):
        assert f"summary.methods.{m}.ci95" in seen and f"summary.methods.{m}.diff_vs_scbf" in seen


def test_size_results_and_recordings_recorded(report):
    out = report["out"]
    assert json.loads((out / "results" / "index.json").read_text())["size"] == "quick"
    assert json.loads((out / "build.json").read_text())["size"] == "quick"
    assert "Size quick" in report["md"]
    for name in (
        "pendulum",
        "polynomial-s010",
        "polynomial-s015",
        "verification-pendulum",
        "verification-polynomial-s010",
        "verification-pendulum-mismatch",
        "verification-pendulum-mismatch-noisy",
        "obstacles",
    ):
        assert (out / "recordings" / f"{name}.rrd").stat().st_size > 1000


def test_mismatch_table_matches_results_json(report):
    """Every number of the mismatch table is the one in results/mismatch-*.json (both units, every method), and
    each row's safe rate and paired difference to the full oracle are recomputed from the unit's per-trajectory
    safe flags (a row paired with the wrong run, or a rate not from its flags, fails)."""
    import numpy as np

    from ddscbf_gp.stats import paired_difference

    out, tables = report["out"], report["page"].tables
    header, *rows = tables["table-mismatch"]
    units = {u: json.loads((out / "results" / f"mismatch-{u}.json").read_text()) for u in MISMATCH_UNITS}

    def flags(m):
        K = m["trajectories"]
        return np.unpackbits(np.frombuffer(bytes.fromhex(m["safe_flags"]), dtype=np.uint8))[:K].astype(bool)

    seen = set()
    for row in rows:
        for attrs, text in row[2:]:
            assert "data-src" in attrs, f"a number without a source: {text!r}"
            file, path = attrs["data-src"].split("#")
            data = json.loads((out / "results" / file).read_text())
            assert text == fmt(lookup(data, path), attrs["data-fmt"]), (file, path, text)
            seen.add((file, path))
    for uid, u in units.items():
        ms = u["summary"]["methods"]
        ref = flags(ms["oracle"])
        for m, v in ms.items():
            safe = flags(v)
            assert abs(safe.mean() - v["safe_rate"]) < 1e-12
            if m != "oracle":  # the reference itself is written as [0, 0, 0]
                assert np.allclose(paired_difference(safe, ref), v["diff_vs_oracle"])
            for field in ("safe_rate", "ci95", "diff_vs_oracle", "diff_vs_scbf", "fallbacks"):
                assert (f"mismatch-{uid}.json", f"summary.methods.{m}.{field}") in seen
        assert u["summary"]["drift"]["learned"] == u["drift"]["learned"]
        assert {r["decision"] for r in u["drift"]["rows"]} <= {"declared zero", "dropped", "learned"}
        assert u["trajectories"] == 100  # the quick size
    assert len(rows) == sum(len(u["summary"]["methods"]) for u in units.values())
    assert (
        "guarantee" not in report["md"].split("Unknown drift: pendulum-mismatch", 1)[1].split("\n## ", 1)[0]
    )


def test_second_build_reuses_the_cache(report):
    out = report["out"]
    results = {p.name: p.read_bytes() for p in (out / "results").glob("*.json")}
    seconds = build(out)
    log = json.loads((out / "build.json").read_text())
    assert {u["status"] for u in log["units"].values()} == {"cached"}, log["units"]
    assert log["critical_path"]["chain"] == [] and log["critical_path"]["longest_unit"] in log["units"]
    assert seconds > 0  # its time is in build.json, not asserted (a shared machine is noisy)
    assert (out / "report.html").read_text() == report["html"]
    assert (out / "report.md").read_text() == report["md"]
    assert {p.name: p.read_bytes() for p in (out / "results").glob("*.json")} == results


def test_logs_table_matches_results_json(report):
    """Each row of the logs table is recomputed from results/logs-*.json: the safe rate from the unit's flags and
    the paired difference from those flags and its own (system, noise) baselines' SCBF flags (a row paired with
    the wrong unit, or a rate not from its flags, fails); so are the margin-price rows."""
    from ddscbf_gp.stats import paired_difference
    from reports.sections.format import margin_label
    from reports.stages.logs import unflag

    out, tables = report["out"], report["page"].tables
    header, *rows = tables["table-logs"]
    # a β·sd number never appears without what it is: a pointwise band, no uniform or closed-loop guarantee
    betas = [[t for _, t in r][5] for r in rows if [t for _, t in r][5].startswith("β·sd")]
    assert betas and all("pointwise" in b and "no uniform or closed-loop guarantee" in b for b in betas)
    units = {p.name: json.loads(p.read_text()) for p in (out / "results").glob("logs-*.json")}

    def scbf_of(system, ns):
        base = units[f"logs-{system}-x{ns:g}-baselines.json"]
        return unflag(base["methods"]["scbf"]["safe"])

    def pp(d):
        return f"{100 * d[0]:+.1f} [{100 * d[1]:+.1f}, {100 * d[2]:+.1f}]"

    want = {}
    for name, u in units.items():
        for r in u.get("runs", []) if "source" in u else []:
            system = name.removeprefix("logs-").split("-x", 1)[0]
            safe = unflag(r["safe"])
            assert abs(safe.mean() - r["safe_rate"]) < 1e-12
            d = paired_difference(safe, scbf_of(system, u["noise_scale"]))
            key = (
                system,
                f"×{u['noise_scale']:g}",
                f"{u['transitions']:,}",
                u["target"],
                margin_label(r["margin"]),
                u["source"],
            )
            want[key] = (f"{100 * r['safe_rate']:.1f}%", pp(d))
    seen = 0
    for row in rows:
        cells = [text for _, text in row]
        source = "rollouts" if cells[3].startswith("logs") else "algorithm1"
        key = (cells[0], cells[1], cells[2], cells[4], cells[5], source)
        rate, diff = want[key]
        assert cells[6].startswith(rate) and cells[7] == diff, (key, cells)
        seen += 1
    assert seen == len(want) >= 6
    price = units["logs-pendulum-x10-margin-price.json"]
    _, *prow = tables["table-logs-price-pendulum"]
    own = unflag(price["scbf"]["safe"])  # the price unit pairs with its own SCBF run (its own K)
    assert [[t for _, t in r][3] for r in prow[1:]] == [
        pp(paired_difference(unflag(r["safe"]), own)) for r in price["runs"]
    ]
    assert len(prow) - 1 == len(price["runs"]) >= 5
    assert {r["kind"] for r in price["runs"]} == {"floor", "learned"}
