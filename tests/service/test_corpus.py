"""The broken-input corpus (tests/service/corpus/cases.py, issue 16): every case gets a 4xx problem+json naming the
problem, none a 5xx, and the server is healthy after each."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from tests.service import helpers as h
from tests.service.corpus.cases import cases

CASES = cases()


def test_the_corpus_is_big_enough():
    assert len(CASES) >= 60 and len({c.name for c in CASES}) == len(CASES)


@pytest.fixture(scope="module")
def ctx(tmp_path_factory, rig, sim_log):
    s = h.settings(tmp_path_factory.mktemp("corpus") / "data", embedded_worker=False, max_upload_bytes=2 << 20)
    with h.app_client(s) as c:
        assert c.post("/v1/rigs", json={"id": "corpus-rig", "rig": rig.to_dict()}).status_code == 201
        yield SimpleNamespace(client=c, rig=rig, log=sim_log.read_bytes(), upload_id=h.upload(c, sim_log))


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_a_broken_input_gets_a_4xx_problem(ctx, case):
    c = ctx.client
    url = case.url(ctx) if callable(case.url) else case.url
    kw: dict = {"headers": dict(case.headers)}
    if case.json_body is not None:
        kw["json"] = case.json_body(ctx) if callable(case.json_body) else case.json_body
    elif case.body is not None:
        kw["content"] = case.body(ctx) if callable(case.body) else case.body
    if case.data is not None:
        kw["data"] = case.data(ctx)
    if case.files is not None:
        kw["files"] = case.files(ctx)
    r = c.request(case.method, url, **kw)
    assert r.status_code < 500, f"{case.name}: {r.status_code} {r.text[:400]}"
    b = h.assert_problem(r, case.status, case.code)
    assert b["detail"], b
    if case.needle is not None:
        assert case.needle.lower() in b["detail"].lower(), b["detail"]
    assert "/tmp/" not in r.text and str(h.REPO) not in r.text, r.text[:400]  # no server paths
    assert c.get("/healthz").status_code == 200
    s = c.app.state.services
    assert list(s.uploads.tmp.glob("*.part")) == []  # nothing half-written left behind
