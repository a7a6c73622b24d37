"""pytest setup: one thread (the machine is shared) and reproducible random inputs.

The package is imported as installed (``pip install -e .``, or ``PYTHONPATH=<checkout>`` during
development); the test helpers (``oracles``, ``mjcf_gen``) are importable because ``pyproject.toml`` puts
``tests/`` on pytest's ``pythonpath``.

Every test starts with torch's and numpy's global generators seeded from its own node id, so a failure
reproduces when the test is run alone; tests that draw random inputs take the ``gen`` (torch) or ``rng``
(numpy) fixture, seeded the same way, instead of a generator shared across tests.
"""
import zlib

import numpy as np
import pytest
import torch

torch.set_num_threads(1)


def _seed(request) -> int:
    return zlib.crc32(request.node.nodeid.encode())


@pytest.fixture(autouse=True)
def _seed_global_rngs(request):
    s = _seed(request)
    torch.manual_seed(s)
    np.random.seed(s)


@pytest.fixture
def gen(request) -> torch.Generator:
    """A torch generator seeded from the test's node id."""
    return torch.Generator().manual_seed(_seed(request))


@pytest.fixture
def rng(request) -> np.random.Generator:
    """A numpy generator seeded from the test's node id."""
    return np.random.default_rng(_seed(request))


def pytest_addoption(parser):
    parser.addoption("--oracle-errors", action="store_true",
                     help="print the worst relative error measured per oracle comparison (tests/oracles.py)")


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    if not config.getoption("--oracle-errors"):
        return
    import oracles

    terminalreporter.section("worst relative errors per oracle comparison")
    for k, v in sorted(oracles.MEASURED.items()):
        terminalreporter.write_line(f"{v:10.2e}  {k}")
