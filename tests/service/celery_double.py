"""The Celery app for service tests (``celery -A tests.service.celery_double worker``): the service's worker module
with the engine the tests choose injected before it runs a task (the engine double, or the real engine with
``CALIBBEV_TEST_REAL_ENGINE=1``)."""

from __future__ import annotations

from service import worker
from tests.service.helpers import engine_factory_for_tests

worker.use_engine(engine_factory_for_tests())
app = worker.app
