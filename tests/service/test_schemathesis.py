"""Property-based API testing from the OpenAPI document (schemathesis, 20 examples per operation): no generated
request gets a 5xx. /readyz is left out: without a worker its documented answer is a 503.

The app is built when the module is collected (schemathesis parametrizes from a schema object; its fixture-based
loader does not work with this pytest), in a temporary folder removed at exit.
"""

from __future__ import annotations

import atexit
import shutil
import tempfile
from pathlib import Path

import pytest

schemathesis = pytest.importorskip("schemathesis")
from hypothesis import HealthCheck, settings  # noqa: E402
from schemathesis.checks import not_a_server_error  # noqa: E402

from tests.service import helpers as h  # noqa: E402

KEY = "schemathesis-admin-key-0123456789"


def _app():
    from service.app import create_app

    data = Path(tempfile.mkdtemp(prefix="calibbev-schemathesis-"))
    atexit.register(shutil.rmtree, data, ignore_errors=True)
    s = h.settings(data, embedded_worker=False, max_upload_bytes=2**20, max_body_bytes=256 * 1024,
                   api_keys=[{"name": "st", "key": KEY, "scopes": ["admin"]}])
    app = create_app(s)
    app.state.services.db.migrate()  # what the lifespan does; no worker is needed to test the API surface
    return app


schema = schemathesis.openapi.from_asgi("/openapi.json", _app()).exclude(path="/readyz")


@pytest.mark.slow
@schema.parametrize()
@settings(max_examples=20, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)
def test_no_generated_request_gets_a_server_error(case):
    case.call_and_validate(headers={"X-API-Key": KEY}, checks=[not_a_server_error])
