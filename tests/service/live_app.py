"""The app factory for service tests that run a server in its own process (``uvicorn --factory
tests.service.live_app:create_app``): the service as ``calibbev serve`` builds it, with the engine the tests choose
injected (the engine double, or the real engine with ``CALIBBEV_TEST_REAL_ENGINE=1``)."""

from __future__ import annotations

from fastapi import FastAPI

from service.app import create_app as create_service_app
from tests.service.helpers import engine_factory_for_tests


def create_app() -> FastAPI:
    return create_service_app(engine_factory=engine_factory_for_tests())
