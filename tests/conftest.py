"""Test ordering and isolation for parallel runs.

The modules that train end to end (minutes each) are collected first, so that pytest-xdist
starts them on separate workers at the beginning instead of leaving one worker with a long test
at the end while the others are idle (longest tasks first). The order is a fixed function of
the module names, the same on every worker, as xdist requires."""

from __future__ import annotations

import pytest
import torch

# slowest first: the regression trainings, then the recipes run end to end, then compilation
FIRST = ("test_regression.py", "test_recipes.py", "test_compile.py")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    def rank(item: pytest.Item) -> int:
        name = item.path.name
        return FIRST.index(name) if name in FIRST else len(FIRST)

    items.sort(key=rank)  # stable: the order within a module is kept


@pytest.fixture(autouse=True)
def _ieee_floats_after_each_test():
    """Flush-to-zero is process-wide: whatever a test ran (a benchmark's ``main``, a recipe),
    the next test in the same worker starts with IEEE denormals, as Hypothesis requires."""
    yield
    torch.set_flush_denormal(False)
