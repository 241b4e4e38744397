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
