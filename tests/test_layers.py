"""Layering of the house: what each surface imports, and the concepts that moved down a layer."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import torch

from ddscbf_gp import load_system

ROOT = Path(__file__).resolve().parent.parent


def _imported(stmt: str, mods: tuple[str, ...]) -> list[str]:
    code = f"import sys; {stmt}; print(','.join(m for m in {mods!r} if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    return [m for m in out.stdout.strip().split(",") if m]


def test_figures_do_not_import_rerun():
    assert _imported("import reports.figures", ("rerun",)) == []


def test_filters_and_colors_import_no_recording_or_monte_carlo():
    assert _imported("import ddscbf_gp.colors, ddscbf_gp.filters", ("rerun", "ddscbf_gp.montecarlo")) == []


def test_action_lives_in_the_filter_layer():
    from ddscbf_gp import filters, montecarlo

    assert montecarlo.Action is filters.Action


def test_barrier_boundary_lines_lie_on_h_zero():
    system = load_system("pendulum")
    lines = system.barrier.boundary_lines(resolution=201)
    assert len(lines) == 1 and lines[0].shape[1] == 2 and lines[0].shape[0] > 100
    h = system.barrier.value(torch.as_tensor(lines[0]))
    assert float(h.abs().max()) < 1e-3  # linear interpolation on a 201² grid of a quadratic h
    assert np.allclose(lines[0][0], lines[0][-1])  # the ellipse is closed


def test_one_nominal_controller_factory():
    import pytest

    from ddscbf_gp import ConfigError
    from ddscbf_gp.controllers import make_nominal
    from ddscbf_gp.experiments import load_experiment, nominal_controller
    from ddscbf_gp.montecarlo import nominal_policy

    system = load_system("pendulum")
    x = system.barrier.sample(20, torch.Generator().manual_seed(0))
    exp = load_experiment("pendulum")
    assert torch.equal(nominal_controller(exp, system)(x), system.nominal(x))
    assert torch.equal(nominal_policy(system)(x).u, system.dynamics.inputs.clip(make_nominal(system)(x)))
    assert torch.equal(make_nominal(system, "linear", K=[[5.25, 0.0]])(x), (-5.25 * x[:, :1]).clamp(-5, 5))
    assert torch.equal(make_nominal(system, "zero")(x), torch.zeros(20, 1, dtype=torch.float64))
    assert make_nominal(system, "clf")(x).shape == (20, 1)
    with pytest.raises(ConfigError, match="kind: got 'pid'"):
        make_nominal(system, "pid")
    with pytest.raises(ConfigError, match="K: a linear nominal controller needs K"):
        make_nominal(system, "linear")


#: The house's layers, lowest first (DESIGN.md §7, "no arrow runs up this list"): every module of ddscbf_gp.
LAYERS = [
    "errors",
    "_checks",
    "_threads",
    "provenance",
    "box",
    "stats",
    "barriers",
    "single_state",
    "sde",
    "systems",
    "estimators",
    "data",
    "learners",
    "margins",
    "qp",
    "filters",
    "learned",
    "shield",
    "colors",
    "controllers",
    "montecarlo",
    "experiments",
    "sweeps",
    "gym",
    "recording",
    "cli",
]

#: Layers inside a package, lowest first (a module may import only those before it, and the layers above).
SUBLAYERS = {
    "learners": [
        "_exact_mll",
        "base",
        "kernels",
        "posterior",
        "gpytorch_model",
        "gp_fit",
        "gp",
        "mlp",
        "cell_fit",
        "sigma",
        "drift",
    ],
    "margins": [
        "core",
        "heuristic",
        "lederer",
        "paper",
        "sigma",
        "band",
        "cells",
        "serialise",
        "compute",
        "drift",
    ],
    "barriers": ["core", "specs"],
    "data": ["algorithm1", "logs", "cells"],
    "filters": ["config", "terms", "safety_filter"],
    "cli": ["app", "log_commands", "system_commands", "fit_command", "run_commands"],
    "qp": ["problem", "exact", "enum", "per_state", "piqp_backend", "cvxpy_backend"],
    "systems": ["base", "pendulum", "polynomial", "benchmark", "obstacles", "wall"],
    "experiments": ["schema", "results", "steps", "logs", "sigma", "barriers", "run"],
    "recording": ["validate", "blueprint", "recorder", "read", "barriers", "run"],
}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _absolute_imports(path: Path) -> set[str]:
    """Every ``ddscbf_gp`` module ``path`` imports (relative imports resolved; top-level and lazy alike)."""
    import ast

    mod = _module_name(path)
    base = mod.split(".") if path.name == "__init__.py" else mod.split(".")[:-1]
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.level:
            target = ".".join(base[: len(base) - node.level + 1] + ([node.module] if node.module else []))
            if node.module is None:
                out.update(f"{target}.{a.name}" for a in node.names)
            else:
                out.add(target)
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "ddscbf_gp":
            out.add(node.module)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.split(".")[0] == "ddscbf_gp")
    return out


def test_no_module_imports_a_higher_layer():
    """Every module of ddscbf_gp against LAYERS and SUBLAYERS (the package root, for ``__version__``, is allowed)."""
    problems = []
    for path in sorted((ROOT / "ddscbf_gp").rglob("*.py")):
        mod = _module_name(path).split(".")
        if len(mod) == 1:
            continue  # ddscbf_gp/__init__.py: the public surface re-exports from every layer
        layer = mod[1]
        assert layer in LAYERS, f"ddscbf_gp.{layer} is missing from LAYERS"
        for dep in sorted(_absolute_imports(path)):
            d = dep.split(".")
            if len(d) == 1 or d[1] == "__version__":
                continue
            if d[1] != layer:
                if LAYERS.index(d[1]) > LAYERS.index(layer):
                    problems.append(f"{'.'.join(mod)} imports the higher layer {dep}")
            elif len(mod) > 2 and len(d) > 2 and layer in SUBLAYERS:
                sub = SUBLAYERS[layer]
                assert mod[2] in sub and d[2] in sub, (
                    f"{'.'.join(mod)} / {dep}: missing from SUBLAYERS[{layer!r}]"
                )
                if sub.index(d[2]) > sub.index(mod[2]):
                    problems.append(f"{'.'.join(mod)} imports the higher sub-layer {dep}")
    assert problems == []


def test_mlp_imports_no_private_name_of_gp():
    import ast

    tree = ast.parse((ROOT / "ddscbf_gp" / "learners" / "mlp.py").read_text())
    private = [
        a.name
        for node in ast.walk(tree)
        if isinstance(node, ast.ImportFrom) and node.module in ("gp", "ddscbf_gp.learners.gp")
        for a in node.names
        if a.name.startswith("_")
    ]
    assert private == []
    assert not any(isinstance(n, ast.ImportFrom) and n.module == "gp" for n in ast.walk(tree))


def test_the_library_does_not_import_verification():
    """Only the command line (``ddscbf-gp verify``, the application on top) runs the checks."""
    for path in sorted((ROOT / "ddscbf_gp").rglob("*.py")):
        if "cli" in path.relative_to(ROOT / "ddscbf_gp").parts[:1]:
            continue
        assert not any(d.split(".")[0] == "verification" for d in _imports_any(path)), path


def _imports_any(path: Path) -> set[str]:
    import ast

    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and not node.level and node.module:
            out.add(node.module)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
    return out


def _imports(path: Path) -> set[str]:
    import ast

    out = set()
    for node in ast.walk(ast.parse(path.read_text())):  # top-level and function-level (lazy) imports alike
        if isinstance(node, ast.ImportFrom) and node.level == 1 and node.module:
            out.add(node.module.split(".")[0])
        elif (
            isinstance(node, ast.ImportFrom) and node.level == 2 and node.module
        ):  # from ..x inside a package
            out.add(node.module.split(".")[0])
    return out


def test_the_loop_api_imports_no_higher_layer():
    pkg = ROOT / "ddscbf_gp"
    for mod in ("filters", "learned", "shield", "gym", "colors"):
        rank = LAYERS.index(mod)
        paths = sorted((pkg / mod).rglob("*.py")) if (pkg / mod).is_dir() else [pkg / f"{mod}.py"]
        for path in paths:
            for dep in _imports(path) - {mod, *SUBLAYERS.get(mod, [])}:  # its own sub-modules
                assert LAYERS.index(dep) < rank, f"ddscbf_gp.{mod} imports the higher layer {dep}"
