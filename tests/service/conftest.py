"""Fixtures of the service tests (see helpers.py for the engine switch, CALIBBEV_TEST_REAL_ENGINE=1)."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.service import helpers as h


def pytest_configure(config: pytest.Config) -> None:
    # starlette.testclient warns that it prefers httpx2; the tests use the httpx that the project depends on.
    config.addinivalue_line("filterwarnings", "ignore::starlette.exceptions.StarletteDeprecationWarning")


@pytest.fixture(scope="session")
def rig():
    """The small surround rig (6 cameras 64x48, lidar_top): the simulated logs' ground truth."""
    return h.small_rig()


@pytest.fixture(scope="session")
def sim_frames(rig):
    return h.simulate_frames(rig, 3)


@pytest.fixture(scope="session")
def sim_log(tmp_path_factory: pytest.TempPathFactory, rig, sim_frames) -> Path:
    """A 3-frame simulated MCAP log of ``rig`` (ground truth embedded)."""
    from calibbev.data.mcap_write import write_log

    return write_log(tmp_path_factory.mktemp("log") / "drive.mcap", rig, sim_frames, image_format="png")


@pytest.fixture(scope="session")
def prior(rig):
    """A wrong prior for lidar_top: 2 degrees of yaw and 10 cm off."""
    return h.perturbed(rig, "lidar_top", 2.0, 0.10)
