import os

import pytest
import torch

torch.set_num_threads(int(os.environ.get("DDSCBF_TEST_THREADS", "2")))


def pytest_addoption(parser):
    parser.addoption(
        "--stat-seed", type=int, default=None, help="offset added to every statistical test's seed"
    )


@pytest.fixture
def stat_seed(request):
    """Base seed of a statistical test; `--stat-seed K` re-runs the suite with other seeds."""
    offset = request.config.getoption("--stat-seed")
    return 1234 + (offset or 0) * 7919


@pytest.fixture
def gen(stat_seed):
    return torch.Generator().manual_seed(stat_seed)
