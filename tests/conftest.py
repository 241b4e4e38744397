import os

import pytest
import torch

# One torch thread per pytest-xdist worker (`make test` runs one worker per core; two threads each would
# oversubscribe the cores, and torch with 2 threads is erratic on small tensors, DESIGN.md §5); 2 otherwise.
_THREADS = "1" if os.environ.get("PYTEST_XDIST_WORKER") else "2"
torch.set_num_threads(int(os.environ.get("DDSCBF_TEST_THREADS", _THREADS)))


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


#: the longest test files, collected first: ``make test`` hands whole files to its workers in collection order
#: (``--dist loadfile``), so a long file started last would leave the other worker idle at the end
LONG_FILES = ("tests/reports/test_report.py", "tests/test_sweeps.py", "tests/reports/test_bench.py")


def pytest_collection_modifyitems(session, config, items):
    def rank(item) -> int:
        path = str(item.path.relative_to(config.rootpath)) if hasattr(item, "path") else ""
        return LONG_FILES.index(path) if path in LONG_FILES else len(LONG_FILES)

    items.sort(key=rank)  # stable: the order within each file, and of every other file, is kept
