"""Tests run on Warp's CPU device unless ``--cuda`` is given."""

import pytest
import warp as wp


def pytest_addoption(parser):
    parser.addoption("--cuda", action="store_true", default=False, help="run the tests on cuda:0")


def pytest_configure(config):
    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    device = "cuda:0" if config.getoption("--cuda") else "cpu"
    wp.set_device(device)


@pytest.fixture(scope="session")
def device() -> str:
    return str(wp.get_device())
