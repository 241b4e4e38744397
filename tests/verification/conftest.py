"""The contexts the verification tests share: each system's --quick :class:`verification.Context`, built once
per test module (``--stat-seed`` offsets the root seed)."""

import pytest

from verification import Context


@pytest.fixture(scope="module")
def quick_ctx(request):
    offset = request.config.getoption("--stat-seed") or 0
    return Context.build("pendulum", quick=True, seed=offset)


@pytest.fixture(scope="module")
def quick_poly(request):
    offset = request.config.getoption("--stat-seed") or 0
    return Context.build("polynomial-s010", quick=True, seed=offset)
