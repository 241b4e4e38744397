"""The oracle rule, checked on the source (AST): only the allowed places read the true diffusion.

Reading = an attribute access ``.oracle`` (the :class:`DiffusionOracle` on a ``System``), the sampler's
name-mangled ``__oracle`` / ``_EulerMaruyamaSampler__oracle`` (also as a ``getattr`` string), or the name
``DiffusionOracle``. Existence checks ``x.oracle is None`` / ``is not None`` read nothing and are allowed
everywhere. The allowed readers are the list of docs/concepts/oracle-rule.md: the system definition itself, the
SCBF oracle baseline, ``verification/``, and the named evaluation points that compare a result with the truth.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SCANNED = ("ddscbf_gp", "reports", "examples")
ALLOWED_FILES = (
    "ddscbf_gp/systems/base.py",  # defines System, DiffusionOracle and the sampler
    "ddscbf_gp/systems/__init__.py",  # re-exports DiffusionOracle (the type), reads nothing
)
ALLOWED_DIRS = ("verification/",)
ALLOWED_FUNCTIONS = {  # (file, top-level function): why
    ("ddscbf_gp/filters/terms.py", "oracle_delta"): "the SCBF oracle baseline",
    ("ddscbf_gp/filters/terms.py", "full_oracle_delta"): "the full oracle baseline (true b and true drift)",
    (
        "ddscbf_gp/filters/terms.py",
        "_full_oracle_terms",
    ): "the full oracle baseline of several barriers (true drift error added)",
    (
        "ddscbf_gp/filters/terms.py",
        "oracle_terms",
    ): "the SCBF oracle baseline of several barriers (Δ_h and Δ_ψ)",
    (
        "ddscbf_gp/cli/system_commands.py",
        "_true_error",
    ): "evaluation: collect/inspect error of the estimates against the true Δ",
    ("ddscbf_gp/cli/fit_command.py", "fit"): "evaluation: the fitted Δ̂ against the true Δ on a grid of C",
    ("ddscbf_gp/recording/run.py", "record_run"): "evaluation: the true Δ drawn beside Δ̂ in a recording",
    ("reports/stages/__init__.py", "learned_stats"): "evaluation: report statistics of Δ̂ against the true Δ",
    ("reports/stages/__init__.py", "estimator_stats"): "evaluation: report errors of the estimators",
    ("reports/stages/__init__.py", "learning_arrays"): "evaluation: the true Δ in Figs. 1-2",
    (
        "ddscbf_gp/cli/log_commands.py",
        "fit_log_command",
    ): "evaluation: fit --target sigma / logs, Δ̂ against the true Δ",
    ("reports/stages/logs.py", "learned_run"): "evaluation: the logs stage's errors of Δ̂ against the true Δ",
    ("reports/stages/logs.py", "figure_arrays"): "evaluation: the logs figure's error of Δ̂ beside the margin",
    ("reports/stages/logs.py", "second_barrier"): "evaluation: errors of Δ̂ for the second barrier",
    (
        "reports/stages/logs.py",
        "margin_price",
    ): "the oracle baseline itself with a margin r·|Δ| (the margin-price study)",
    (
        "reports/stages/mismatch.py",
        "true_drift_error",
    ): "evaluation: the true drift error f_true − f against d̂ (the mismatch section's statistics and figure)",
    ("reports/studies/replicates.py", "main"): "evaluation: Σ-mode vs Δ-mode errors on Algorithm-1 data",
    (
        "reports/studies/band_seeds.py",
        "seed_row",
    ): "evaluation: the band's excess over the true Δ per data seed",
    (
        "reports/bench/budget.py",
        "bench_user_logs",
    ): "evaluation: the margin's calibration against the true Δ in the user-from-logs bench",
}
HIDDEN = ("__oracle", "_EulerMaruyamaSampler__oracle")


def oracle_reads(rel: str, source: str) -> list[str]:
    """``"file:line function what"`` for every read of the true diffusion in ``source`` outside the allowed places."""
    if rel in ALLOWED_FILES or rel.startswith(ALLOWED_DIRS):
        return []
    tree = ast.parse(source)
    exempt: set[int] = set()
    for node in ast.walk(tree):  # `x.oracle is None` / `is not None`: an existence check, no read of b
        if (
            isinstance(node, ast.Compare)
            and isinstance(node.left, ast.Attribute)
            and node.left.attr == "oracle"
            and all(isinstance(op, ast.Is | ast.IsNot) for op in node.ops)
            and all(isinstance(c, ast.Constant) and c.value is None for c in node.comparators)
        ):
            exempt.add(id(node.left))
    found: list[str] = []

    def visit(node, func: str | None):
        for child in ast.iter_child_nodes(node):
            f = func
            if func is None and isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef):
                f = child.name
            what = None
            if (
                isinstance(child, ast.Attribute)
                and id(child) not in exempt
                and (child.attr == "oracle" or child.attr.endswith(HIDDEN))
            ):
                what = f".{child.attr}"
            elif (isinstance(child, ast.Name) and child.id == "DiffusionOracle") or (
                isinstance(child, ast.alias) and child.name == "DiffusionOracle"
            ):
                what = "DiffusionOracle"
            elif (
                isinstance(child, ast.Constant)
                and isinstance(child.value, str)
                and child.value.endswith(HIDDEN)
            ):
                what = f"string {child.value!r}"
            elif (
                isinstance(child, ast.Call)
                and isinstance(child.func, ast.Name)
                and child.func.id == "getattr"
                and len(child.args) >= 2
                and isinstance(child.args[1], ast.Constant)
                and child.args[1].value == "oracle"
            ):
                what = "getattr(..., 'oracle')"
            if what and (rel, f) not in ALLOWED_FUNCTIONS:
                found.append(f"{rel}:{child.lineno} {f or '<module>'} {what}")
            visit(child, f)

    visit(tree, None)
    return found


def _sources():
    for top in SCANNED:
        for p in sorted((ROOT / top).rglob("*.py")):
            yield p.relative_to(ROOT).as_posix(), p.read_text()


def test_only_allowed_modules_read_the_true_diffusion():
    bad = [hit for rel, src in _sources() for hit in oracle_reads(rel, src)]
    assert not bad, (
        "reads of the true diffusion outside the allowed list (docs/concepts/oracle-rule.md):\n"
        + "\n".join(bad)
    )


@pytest.mark.parametrize(
    "rel, planted",
    [
        ("ddscbf_gp/learners/gp.py", "def leak(system, x):\n    return system.oracle.b(x)\n"),
        (
            "ddscbf_gp/data/algorithm1.py",
            "def leak(system, x):\n    return system.sampler()._EulerMaruyamaSampler__oracle.b(x)\n",
        ),
        (
            "ddscbf_gp/margins/compute.py",
            "def leak(s):\n    return getattr(s.sampler(), '_EulerMaruyamaSampler__oracle')\n",
        ),
        ("ddscbf_gp/montecarlo.py", "def leak(s):\n    return getattr(s, 'oracle').b\n"),
        (
            "ddscbf_gp/cli/system_commands.py",
            "def inspect(s, x):\n    return s.oracle.delta(x, s.barrier)\n",
        ),  # inspect is no evaluation point
        ("reports/bench/__init__.py", "from ddscbf_gp.systems import DiffusionOracle\n"),
    ],
)
def test_planted_access_is_caught(rel, planted):
    src = (ROOT / rel).read_text() + "\n\n" + planted
    assert oracle_reads(rel, src), f"a planted read in {rel} was not caught"


def test_existence_checks_and_allowed_places_pass():
    assert oracle_reads("ddscbf_gp/learners/gp.py", "def ok(s):\n    return s.oracle is None\n") == []
    assert oracle_reads("verification/base.py", "def ok(s, x):\n    return s.oracle.b(x)\n") == []
    page = (ROOT / "docs" / "concepts" / "oracle-rule.md").read_text()
    for (rel, func), _why in ALLOWED_FUNCTIONS.items():  # the docs page names every allowed reader
        stem = (
            Path(rel).parent.name if Path(rel).stem == "__init__" else Path(rel).stem
        )  # a package: its name
        assert f"{stem}.{func}" in page or f"`{func}`" in page, (rel, func)
