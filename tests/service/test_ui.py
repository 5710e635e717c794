"""The review page's routes (service/ui) without a browser: what is served, with which headers, to whom, and that it
stays out of the API's contract. The browser drives the pages in test_ui_browser.py."""

from __future__ import annotations

import re
from html.parser import HTMLParser

import pytest

from service.ui import ASSETS, CONTENT_SECURITY_POLICY, STATIC_DIR
from tests.service import helpers as h

KEY = "ui-test-read-key-0123456789"
PAGES = ("/ui/", "/ui/upload", "/ui/rigs", "/ui/rigs/van-042", "/ui/jobs/job_01ARZ3NDEKTSV4RRFFQ69G5FAV")


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory):
    s = h.settings(tmp_path_factory.mktemp("ui") / "data", embedded_worker=False,
                   api_keys=[{"name": "viewer", "key": KEY, "scopes": ["read"]}])
    with h.app_client(s) as c:
        yield c


def test_every_page_path_serves_the_shell_without_a_key(client):
    shell = (STATIC_DIR / "index.html").read_bytes()
    for path in PAGES:
        r = client.get(path)
        assert r.status_code == 200, (path, r.text[:200])
        assert r.headers["content-type"] == "text/html; charset=utf-8"
        assert r.content == shell
        assert r.headers["content-security-policy"] == CONTENT_SECURITY_POLICY
        assert r.headers["x-content-type-options"] == "nosniff" and r.headers["x-frame-options"] == "DENY"
    # the data the page shows still needs the key
    h.assert_problem(client.get("/v1/calibration-jobs"), 401, "unauthorized")
    assert client.get("/v1/calibration-jobs", headers={"X-API-Key": KEY}).status_code == 200
    r = client.get("/ui", follow_redirects=False)
    assert r.status_code == 308 and r.headers["location"] == "/ui/"


def test_static_files_are_typed_cached_by_etag_and_nothing_else_is_served(client):
    for name, media in (("app.js", "text/javascript; charset=utf-8"), ("style.css", "text/css; charset=utf-8")):
        r = client.get(f"/ui/static/{name}")
        assert r.status_code == 200 and r.headers["content-type"] == media
        assert r.content == (STATIC_DIR / name).read_bytes()
        assert r.headers["cache-control"] == "no-cache"
        again = client.get(f"/ui/static/{name}", headers={"If-None-Match": r.headers["etag"]})
        assert again.status_code == 304 and again.content == b""
        assert client.get(f"/ui/static/{name}", headers={"If-None-Match": '"stale"'}).status_code == 200
    for bad in ("/ui/static/index.html", "/ui/static/missing.js", "/ui/static/..%2F__init__.py", "/ui/nothing/here"):
        body = h.assert_problem(client.get(bad), 404, "not-found")
        assert "[a server file]" not in body["detail"], body  # a page path is words for the client, not a server path
    assert "/ui/nothing/here" in client.get("/ui/nothing/here").json()["detail"]


def test_ui_routes_are_not_in_the_openapi_document(client):
    paths = client.get("/openapi.json").json()["paths"]
    assert paths and not [p for p in paths if p.startswith("/ui")]
    assert "/v1/calibration-jobs/{job_id}" in paths


class _Tags(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.tags: list[tuple[str, dict[str, str | None]]] = []
        self.inline_script = False

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        self.tags.append((tag, dict(attrs)))

    def handle_data(self, data: str) -> None:
        if self.tags and self.tags[-1][0] == "script" and data.strip():
            self.inline_script = True


def test_the_page_keeps_to_its_content_security_policy():
    """The CSP allows no inline script or style: the shell has none, and the script writes data as text (never
    innerHTML), sets styles through the CSSOM (never a style attribute) and evaluates no strings."""
    parser = _Tags()
    parser.feed((STATIC_DIR / "index.html").read_text())
    assert not parser.inline_script
    for tag, attrs in parser.tags:
        assert "style" not in attrs and not any(a.startswith("on") for a in attrs), (tag, attrs)
        if tag == "script":
            assert attrs["src"] == "/ui/static/app.js"
    assert {"app.js", "style.css", "index.html"} <= set(ASSETS)
    script = (STATIC_DIR / "app.js").read_text()
    for pattern in (r"\.innerHTML\b", r"\.outerHTML\b", r"insertAdjacentHTML", r"document\.write", r"\beval\(",
                    r"new Function\(", r"setAttribute\(\s*[\"']style", r"setTimeout\(\s*[\"'`]"):
        assert not re.search(pattern, script), pattern
    # every request the script makes goes to the API with the session's key, or is the upload's XMLHttpRequest
    assert set(re.findall(r"\bfetch\(([^,)]+)", script)) == {"path"}
    assert 'x.setRequestHeader("X-API-Key", key)' in script and 'headers["X-API-Key"] = key' in script
