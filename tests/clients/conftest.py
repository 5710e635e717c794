"""Fixtures of the client tests: a real service on loopback (uvicorn subprocess) with the engine double."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.service import helpers as h


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("filterwarnings", "ignore::starlette.exceptions.StarletteDeprecationWarning")


@pytest.fixture(scope="session")
def rig():
    return h.small_rig()


@pytest.fixture(scope="session")
def sim_log(tmp_path_factory: pytest.TempPathFactory, rig) -> Path:
    return h.write_sim_log(tmp_path_factory.mktemp("log") / "drive.mcap", rig, 3)


@pytest.fixture(scope="session")
def server(tmp_path_factory: pytest.TempPathFactory):
    srv = h.LiveServer(tmp_path_factory.mktemp("client-server") / "data")
    try:
        srv.wait_ready()
        yield srv
    finally:
        srv.stop()
