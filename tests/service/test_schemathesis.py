"""Property-based API testing from the OpenAPI document (schemathesis, issue 16): every operation with generated
requests (15 examples each), then stateful sequences along the links schemathesis infers (86 of them: create a rig,
then read, version, apply or delete it; create an upload, then read, inspect or delete it; list, then follow an id;
...). Checked: no 5xx, and every answer conforms to the document (status code, content type, body schema). The
whole module takes ~30 s on 2 cores.

/readyz is left out: without a worker its documented answer is a 503. The app is built when the module is collected
(schemathesis parametrizes from a schema object; its fixture-based loader does not work with this pytest), in a
temporary folder removed at exit: embedded SQLite, the engine double, an admin key sent with every request
(schemathesis leaves it out on purpose in its unauthenticated cases, where the documented 401 conforms).
"""

from __future__ import annotations

import atexit
import shutil
import tempfile
import zlib
from pathlib import Path

import pytest

schemathesis = pytest.importorskip("schemathesis")
from hypothesis import HealthCheck, settings  # noqa: E402
from schemathesis.checks import not_a_server_error  # noqa: E402
from schemathesis.specs.openapi.checks import (  # noqa: E402
    content_type_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from tests.service import helpers as h  # noqa: E402

KEY = "schemathesis-admin-key-0123456789"
CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance, response_schema_conformance]
SETTINGS = settings(deadline=None, suppress_health_check=list(HealthCheck), derandomize=True, database=None)


def _app(data: Path | None = None):
    from service.app import create_app

    if data is None:
        data = Path(tempfile.mkdtemp(prefix="calibbev-schemathesis-"))
        atexit.register(shutil.rmtree, data, ignore_errors=True)
    s = h.settings(data, embedded_worker=False, max_upload_bytes=2**20, max_body_bytes=256 * 1024,
                   api_keys=[{"name": "st", "key": KEY, "scopes": ["admin"]}])
    app = create_app(s, engine_factory=h.engine_factory_for_tests())
    app.state.services.db.migrate()  # what the lifespan does; no worker is needed to test the API surface
    return app


schema = schemathesis.openapi.from_asgi("/openapi.json", _app()).exclude(path="/readyz")


@pytest.mark.slow
@schema.parametrize()
@settings(SETTINGS, max_examples=15)
def test_generated_requests_conform(case):
    case.call_and_validate(headers={"X-API-Key": KEY}, checks=CHECKS)


def _valid_inputs() -> tuple[dict, bytes]:
    """A valid rig (as JSON) and a valid one-frame MCAP log of it: random rigs never pass the rig's own checks
    (quaternion norms, distortion sizes) and random bytes are no MCAP log, so without these no link past a create
    would ever be followed."""
    rig = h.small_rig(32, 24, n_cameras=1)
    folder = Path(tempfile.mkdtemp(prefix="calibbev-schemathesis-log-"))
    atexit.register(shutil.rmtree, folder, ignore_errors=True)
    return rig.to_dict(), h.write_sim_log(folder / "one.mcap", rig, n=1).read_bytes()


class _Stateful(schema.as_state_machine()):
    """Sequences along the inferred links, each on a fresh app and database (what a list operation returns feeds
    later steps, so a database shared between scenarios makes Hypothesis' replays diverge); about half the rig
    creates and uploads carry a valid rig or log."""

    valid: tuple[dict, bytes] | None = None

    def setup(self):
        self.data = Path(tempfile.mkdtemp(prefix="calibbev-schemathesis-"))
        self.app = _app(self.data)

    def teardown(self):
        from service.app import shutdown

        shutdown(self.app.state.services)
        shutil.rmtree(self.data, ignore_errors=True)

    def before_call(self, case):
        # chosen from the generated data, so that a replayed example makes the same choice
        if case.method != "POST" or case.path not in ("/v1/rigs", "/v1/uploads") or zlib.crc32(
                repr((case.body, case.headers)).encode()) % 2:
            return
        cls = type(self)
        if cls.valid is None:
            cls.valid = _valid_inputs()
        rig, log = cls.valid
        if case.path == "/v1/rigs" and isinstance(case.body, dict):
            case.body = {**case.body, "rig": rig}
        elif case.path == "/v1/uploads":
            case.body = log
            case.headers = {k: v for k, v in (case.headers or {}).items() if k.lower() != "x-content-sha256"}

    def get_call_kwargs(self, case):
        return {"headers": {"X-API-Key": KEY}, "app": self.app}

    def validate_response(self, response, case, additional_checks=None, **kwargs):
        case.validate_response(response, checks=CHECKS, headers={"X-API-Key": KEY})


@pytest.mark.slow
def test_stateful_sequences_conform():
    _Stateful.run(settings=settings(SETTINGS, max_examples=12, stateful_step_count=6))
