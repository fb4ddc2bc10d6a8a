"""Test options: ``--device`` picks the Warp device the kernels run on (CPU by default, so the
suite runs in CI without a GPU; ``--device cuda:0`` runs the same tests on the GPU machine)."""

from __future__ import annotations

import pytest


def pytest_addoption(parser):
    parser.addoption("--device", default="cpu", help="Warp device for kernel tests: cpu (default) or cuda:0")


@pytest.fixture(scope="session")
def device(request):
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    name = request.config.getoption("--device")
    return wp.get_device(name)


@pytest.fixture(scope="session")
def database():
    """The default trajectory database (built once, cached on disk by its parameters' hash)."""
    from lightfall.physics.database import load_database

    return load_database()
