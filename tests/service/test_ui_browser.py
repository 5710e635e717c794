"""The review page in a real browser: Debian's headless Chromium driven by Selenium against a real service (uvicorn
in its own process, the tests' engine injected as in test_live_server.py).

* A keyless loopback server: a simulated MCAP log is uploaded through the form (the upload's progress seen moving),
  the job page follows the job live until it has finished, shows the result's per-LiDAR verdict, change and cameras
  as the API gives them, an overlay is opened, toggled between before and after and zoomed, and the result is applied
  as a new rig version; the jobs page follows another job live and filters by rig; the rig page's diff and drift plot
  show the change the job applied.
* A server with API keys: the page asks for a key (and says why), refuses a wrong one, then works with a read key and
  keeps it for the session; API errors (a job that does not exist, a key without the admin scope) are shown as their
  problem's title and detail.

Screenshots go to each test's tmp dir; with ``CALIBBEV_UI_SCREENSHOTS=<folder>`` they are also written there as
``ui_<page>.png`` (1280x800; how docs/images/ui_*.png are made). Selenium is always given the system browser and
driver (``/usr/bin/chromium``, ``/usr/bin/chromedriver``), so Selenium Manager never looks for one on the network;
the tests skip, saying so, only where they are not installed (``apt-get install chromium chromium-driver``, which
.ci/services.sh does as root).
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.service import helpers as h

pytestmark = pytest.mark.slow

CHROMIUM = "/usr/bin/chromium"
CHROMEDRIVER = "/usr/bin/chromedriver"
FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--disable-dev-shm-usage", "--window-size=1280,800")
WIDTH, HEIGHT = 1280, 800
ADMIN_KEY = "ui-browser-admin-key-0123456789"
READ_KEY = "ui-browser-read-key-0123456789"
MISSING_JOB = "job_01ARZ3NDEKTSV4RRFFQ69G5FAV"


def _browser_missing() -> str | None:
    for path, package in ((CHROMIUM, "chromium"), (CHROMEDRIVER, "chromium-driver")):
        if not os.access(path, os.X_OK):
            return f"{path} is not installed (apt-get install {package}; .ci/services.sh installs it as root)"
    return None


@pytest.fixture(scope="module")
def driver(tmp_path_factory: pytest.TempPathFactory):
    missing = _browser_missing()
    if missing:
        pytest.skip(missing)
    webdriver = pytest.importorskip("selenium.webdriver", reason="selenium (the dev extra) is not installed")
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for flag in FLAGS:
        options.add_argument(flag)
    options.add_argument(f"--user-data-dir={tmp_path_factory.mktemp('chromium-profile')}")
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})  # the page's console, read at the end
    d = webdriver.Chrome(service=Service(executable_path=CHROMEDRIVER), options=options)
    try:
        # the page's viewport exactly WIDTH x HEIGHT (the window size includes the browser's own bars)
        d.execute_cdp_cmd("Emulation.setDeviceMetricsOverride", {"width": WIDTH, "height": HEIGHT,
                                                                 "deviceScaleFactor": 1, "mobile": False})
        yield d
    finally:
        d.quit()


# ---------------------------------------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------------------------------------


def _wait(driver, condition, timeout: float = 30.0, what: str = "the page"):
    from selenium.common.exceptions import NoSuchElementException, StaleElementReferenceException
    from selenium.webdriver.support.ui import WebDriverWait

    try:
        return WebDriverWait(driver, timeout, poll_frequency=0.05, ignored_exceptions=(
            NoSuchElementException, StaleElementReferenceException)).until(lambda d: condition(d))
    except Exception as exc:
        main = driver.execute_script("return document.body.innerText")[:1500]
        raise AssertionError(f"waiting for {what}: {exc!r}; the page says:\n{main}") from None


def _css(driver, selector: str):
    from selenium.webdriver.common.by import By

    return driver.find_elements(By.CSS_SELECTOR, selector)


def _one(driver, selector: str, timeout: float = 30.0):
    return _wait(driver, lambda d: (_css(d, selector) or [None])[0], timeout, selector)


def _loaded(driver, timeout: float = 30.0) -> None:
    _wait(driver, lambda d: d.execute_script("return document.getElementById('main').dataset.loaded === 'true' || "
                                             "!!document.querySelector('#main .problem, #auth:not([hidden])')"),
          timeout, "the page to render")


def _shot(driver, tmp: Path, name: str) -> Path:
    path = tmp / f"ui_{name}.png"
    driver.save_screenshot(str(path))
    out = os.environ.get("CALIBBEV_UI_SCREENSHOTS")
    if out:  # for the docs: a 256-colour palette keeps each file small (Pillow comes with matplotlib)
        from PIL import Image

        Path(out).mkdir(parents=True, exist_ok=True)
        with Image.open(path) as img:
            img.convert("RGB").quantize(256, method=Image.Quantize.FASTOCTREE).save(Path(out) / path.name,
                                                                                   optimize=True)
    return path


def _png_pixels(data: bytes) -> Any:
    import cv2
    import numpy as np

    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    assert img is not None and img.size > 0
    return img


def _problem_shown(driver, selector: str = "#main .problem") -> dict[str, str]:
    box = _one(driver, selector)
    return {"title": box.find_element("css selector", ".problem-title").text,
            "detail": box.find_element("css selector", ".problem-detail").text,
            "status": box.get_attribute("data-status"), "code": box.get_attribute("data-code")}


def _script_errors(driver) -> list[dict[str, Any]]:
    """The console's errors other than the failed requests the tests provoke (the 401s, 403s and 404s they check)."""
    return [e for e in driver.get_log("browser") if e["level"] == "SEVERE" and "Failed to load resource" not in
            e["message"]]


def _select(element, value: str) -> None:
    from selenium.webdriver.support.ui import Select

    Select(element).select_by_value(value)


# ---------------------------------------------------------------------------------------------------------------------
# A keyless loopback server: upload, follow, review, apply
# ---------------------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def ui_rig():
    """320x240 cameras: overlays big enough to look at in the screenshots."""
    return h.small_rig(320, 240)


@pytest.fixture(scope="module")
def ui_log(tmp_path_factory: pytest.TempPathFactory, ui_rig) -> Path:
    return h.write_sim_log(tmp_path_factory.mktemp("ui-log") / "drive.mcap", ui_rig, n=3)


@pytest.fixture(scope="module")
def servers(tmp_path_factory: pytest.TempPathFactory):
    """Both servers of this module, started at once (their start-up overlaps the log's simulation and the browser's):
    ``open``, keyless on loopback, one frame per batch and 0.6 s a batch with the engine double (a job runs long
    enough to be seen running); ``keyed``, with an admin and a read key."""
    keys = [{"name": "ops", "key": ADMIN_KEY, "scopes": ["admin"]},
            {"name": "viewer", "key": READ_KEY, "scopes": ["read"]}]
    started: dict[str, h.LiveServer] = {}
    try:
        started["open"] = h.LiveServer(tmp_path_factory.mktemp("ui-live") / "data", env={
            "CALIBBEV_BATCH_SIZE": "1", "CALIBBEV_DOUBLE_BATCH_DELAY_S": "0.6"})
        started["keyed"] = h.LiveServer(tmp_path_factory.mktemp("ui-keys") / "data",
                                        env={"CALIBBEV_API_KEYS": json.dumps(keys)})
        yield started
    finally:
        for srv in started.values():
            srv.stop()


@pytest.fixture(scope="module")
def server(servers, ui_log, driver):
    servers["open"].wait_ready()
    return servers["open"]


def test_upload_follow_review_and_apply_in_a_browser(server, driver, ui_log: Path, ui_rig, tmp_path: Path):
    http = httpx.Client(base_url=server.url, timeout=30)
    prior = h.perturbed(ui_rig, "lidar_top", 2.0, 0.10)
    # the double reports these directions as the engine does for a log that does not pin them all down
    unpinned = {"weak_directions": ["translation along z", "rotation about x"],
                "kept_from_prior": ["translation along z"]}
    prior_d = prior.to_dict()
    prior_d["metadata"] = {**prior_d.get("metadata", {}), "engine_double": unpinned}
    assert http.post("/v1/rigs", json={"id": "van-042", "rig": prior_d}).status_code == 201
    odd = {**h.small_rig(32, 24, n_cameras=1).to_dict(), "name": "<img src=x onerror=alert(1)> & co"}
    assert http.post("/v1/rigs", json={"id": "other-rig", "rig": odd}).status_code == 201

    # --- upload through the form, the progress moving (the browser's upload is throttled to ~1.5 MB/s) ---
    driver.get(f"{server.url}/ui/upload")
    _loaded(driver)
    assert _one(driver, "#auth").get_attribute("hidden") is not None  # loopback without keys: no key asked for
    _one(driver, "#upload-file").send_keys(str(ui_log))
    _select(_one(driver, "#upload-rig"), "van-042")
    driver.execute_cdp_cmd("Network.enable", {})
    driver.execute_cdp_cmd("Network.emulateNetworkConditions", {"offline": False, "latency": 0,
                                                                "downloadThroughput": -1,
                                                                "uploadThroughput": 1_500_000})
    try:
        _one(driver, "#upload-submit").click()
        seen: list[tuple[float, int]] = []
        deadline = time.monotonic() + 60
        while "/ui/jobs/" not in driver.current_url:
            assert time.monotonic() < deadline, driver.execute_script("return document.body.innerText")
            state = driver.execute_script("const b = document.getElementById('upload-progress'); "
                                          "return b ? [b.value, b.dataset.loaded || '0', b.dataset.total || '0'] "
                                          ": null")
            if state is not None:
                seen.append((float(state[0]), int(state[1])))
                assert int(state[2]) in (0, ui_log.stat().st_size)
                if 0.3 < seen[-1][0] < 0.8 and not (tmp_path / "ui_upload.png").exists():
                    _shot(driver, tmp_path, "upload")
            time.sleep(0.03)
    finally:
        driver.execute_cdp_cmd("Network.emulateNetworkConditions", {"offline": False, "latency": 0,
                                                                    "downloadThroughput": -1,
                                                                    "uploadThroughput": -1})
    moving = sorted({f for f, _ in seen if 0.02 < f < 0.98})
    assert len(moving) >= 2, f"the upload's progress was not seen moving: {seen[:5]} ... {seen[-5:]}"
    # the bytes shown only grow and never pass the file's size (the last progress event may come between two polls
    # and the page move on to the job: that the whole file arrived is the upload's size_bytes, checked below)
    loaded = [n for _, n in seen]
    assert loaded == sorted(loaded) and max(loaded) <= ui_log.stat().st_size, loaded
    job_id = driver.current_url.rsplit("/", 1)[1]
    job = http.get(f"/v1/calibration-jobs/{job_id}").json()
    assert job["upload_id"] and job["rig_id"] == "van-042" and job["rig_version"] == 1
    upload = http.get(f"/v1/uploads/{job['upload_id']}").json()
    assert upload["size_bytes"] == ui_log.stat().st_size and upload["filename"] == ui_log.name

    # --- the job page follows the job until it has finished, without a reload ---
    states, stages = [], []
    while True:
        state = driver.execute_script("const s = document.getElementById('job-state'); "
                                      "return s ? s.dataset.state : null")
        if state and (not states or states[-1] != state):
            states.append(state)
            stages.append(driver.execute_script("return document.getElementById('job-stage').textContent"))
        if state in h.FINAL:
            break
        assert len(states) < 10 and time.monotonic() < deadline + 60, states
        time.sleep(0.05)
    assert states[-1] == "succeeded", (states, driver.execute_script("return document.body.innerText"))
    assert set(states[:-1]) & {"queued", "running"}, f"the page never showed the job before it finished: {states}"
    _wait(driver, lambda d: _css(d, "section.lidar"), what="the result")
    result = http.get(f"/v1/calibration-jobs/{job_id}/result").json()
    (lid,) = result["lidars"]
    section = _one(driver, f"section.lidar[data-lidar-id='{lid['lidar_id']}']")
    assert section.get_attribute("data-verdict") == (lid["verdict"] or "")
    assert section.find_element("css selector", ".verdict-reason").text == lid["verdict_reason"]
    delta = section.find_element("css selector", ".delta-from-prior")
    assert delta.text == f"{lid['delta_from_prior']['rot_deg']:.3f}° / {lid['delta_from_prior']['trans_m']:.4f} m"
    assert section.find_element("css selector", ".uncertainty").text.startswith(
        f"±{lid['uncertainty']['rot_deg']:.3f}°")
    assert lid["uncertainty"]["weak_directions"] == unpinned["weak_directions"]
    assert section.find_element("css selector", ".weak-directions").text == \
        "translation along z, rotation about x (the LiDAR's axes)"
    assert section.find_element("css selector", ".kept-from-prior").text == \
        "translation along z (not pinned down by this log)"
    rows = section.find_elements("css selector", "table.cameras tbody tr")
    assert [(r.get_attribute("data-camera-id"), r.get_attribute("data-status")) for r in rows] == \
        [(c["camera_id"], c["status"]) for c in lid["cameras"]]
    assert [r.find_element("css selector", ".message").text for r in rows] == [c["message"] for c in lid["cameras"]]
    assert [r.find_element("css selector", ".camera-delay").text for r in rows] == [
        "—" if c["timing"] is None else f"{round(1e3 * c['timing']['delay_s']):+d} ms" + (" !" if c["timing"]["off"]
                                                                                          else "")
        for c in lid["cameras"]]
    warnings = _one(driver, "#warnings").text
    assert all(w in warnings for w in result["warnings"]) and f"Warnings ({len(result['warnings'])})" in warnings
    _shot(driver, tmp_path, "job")

    # --- an overlay: before / after are its two halves; zoom ---
    cam = next(c for c in lid["cameras"] if c["overlay"])
    section.find_element("css selector", f"button.show-overlay[data-overlay='{cam['overlay']}']").click()
    viewer = _one(driver, f".viewer[data-lidar-id='{lid['lidar_id']}']")
    _wait(driver, lambda d: viewer.get_attribute("data-loaded") == "true", what="the overlay to load")
    assert viewer.get_attribute("data-name") == cam["overlay"] and viewer.get_attribute("data-mode") == "after"
    artifact = _png_pixels(http.get(f"/v1/calibration-jobs/{job_id}/artifacts/{cam['overlay']}").content)
    geometry = ("const v = arguments[0], f = v.querySelector('.frame').getBoundingClientRect(), "
                "i = v.querySelector('img').getBoundingClientRect(), im = v.querySelector('img'); "
                "return [i.left - f.left, i.width, f.width, f.height, im.naturalWidth, im.naturalHeight];")

    def shown(mode: str) -> tuple[list[float], Any]:
        viewer.find_element("css selector", f"button.mode-{mode}").click()
        _wait(driver, lambda d: viewer.get_attribute("data-mode") == mode, what=f"the {mode} view")
        g = driver.execute_script(geometry, viewer)
        return g, _png_pixels(viewer.find_element("css selector", ".frame").screenshot_as_png)

    (after_g, after_px), (before_g, before_px) = shown("after"), shown("before")
    nat_w, nat_h = after_g[4], after_g[5]
    assert (nat_h, nat_w) == artifact.shape[:2]
    for g in (after_g, before_g):  # half the image in view, at the image's aspect ratio
        assert g[1] == pytest.approx(2 * g[2], abs=1) and g[2] / g[3] == pytest.approx(nat_w / 2 / nat_h, rel=0.02)
    assert before_g[0] == pytest.approx(0, abs=1)  # the prior: the left half
    assert after_g[0] == pytest.approx(-after_g[2], abs=1)  # the result: the right half
    assert before_px.shape == after_px.shape and (before_px.astype(int) - after_px.astype(int)).any()
    both_g, _ = shown("both")
    assert both_g[1] == pytest.approx(both_g[2], abs=1) and both_g[0] == pytest.approx(0, abs=1)
    shown("after")
    width_1x = driver.execute_script(geometry, viewer)[2]
    viewer.find_element("css selector", "button.zoom-in").click()
    viewer.find_element("css selector", "button.zoom-in").click()
    assert viewer.get_attribute("data-zoom") == "2"
    assert driver.execute_script(geometry, viewer)[2] == pytest.approx(2 * width_1x, rel=0.01)
    viewer.find_element("css selector", "button.zoom-fit").click()
    assert viewer.get_attribute("data-zoom") == "1"
    driver.execute_script("arguments[0].scrollIntoView({block: 'start'})", viewer)
    _shot(driver, tmp_path, "overlay")

    # --- apply the result as a new rig version ---
    _one(driver, "#apply-result").click()
    calibrated = lid["verdict"] == "calibrated"
    if calibrated:
        done = _one(driver, "#apply-done")
        assert done.get_attribute("data-version") == "2"
        v2 = http.get("/v1/rigs/van-042").json()
        assert (v2["version"], v2["source"], v2["source_job_id"], v2["base_version"]) == (2, "job", job_id, 1)
    else:  # the real engine may confirm the prior: then the API's 409 is what the page shows
        assert _problem_shown(driver, "#action-result .problem")["status"] == "409"

    # --- the jobs page: another job followed live; the filter by rig ---
    second = http.post("/v1/calibration-jobs", json={"upload_id": job["upload_id"], "rig_id": "van-042",
                                                     "rig_version": 1}).json()
    driver.get(f"{server.url}/ui/")
    _loaded(driver)
    row_states = []
    deadline = time.monotonic() + 60
    while not row_states or row_states[-1] not in h.FINAL:
        assert time.monotonic() < deadline, row_states
        s = driver.execute_script("const r = document.querySelector(`tr[data-job-id='${arguments[0]}']`); "
                                  "return r ? r.dataset.state : null", second["id"])
        if s and (not row_states or row_states[-1] != s):
            row_states.append(s)
            if s == "running":
                _shot(driver, tmp_path, "jobs")
        time.sleep(0.05)
    assert row_states[-1] == "succeeded" and set(row_states[:-1]) & {"queued", "running"}, row_states
    first_row = _one(driver, f"tr[data-job-id='{job_id}']")
    line = first_row.find_element("css selector", f".lidar-line[data-lidar-id='{lid['lidar_id']}']")
    assert line.get_attribute("data-verdict") == (lid["verdict"] or "")
    assert line.get_attribute("data-drift") == str(lid["drift"]).lower()
    assert line.find_element("css selector", ".delta").text == \
        f"{lid['delta_from_prior']['rot_deg']:.2f}° / {lid['delta_from_prior']['trans_m']:.3f} m"
    _select(_one(driver, "#filter-rig"), "other-rig")
    _wait(driver, lambda d: "rig_id=other-rig" in d.current_url and d.execute_script(
        "return document.getElementById('main').dataset.loaded === 'true'"), what="the filtered list")
    assert not _css(driver, "tr[data-job-id]") and "No jobs of rig other-rig" in _one(driver, "#jobs-body").text
    _select(_one(driver, "#filter-rig"), "van-042")
    _wait(driver, lambda d: len(_css(d, "tr[data-job-id]")) == 2, what="the rig's two jobs")

    # --- the rigs list shows a rig's name as text, whatever it holds ---
    driver.get(f"{server.url}/ui/rigs")
    _loaded(driver)
    assert _one(driver, "tr[data-rig-id='other-rig'] td:nth-child(2)").text == odd["name"]

    # --- the rig page: versions, the diff in degrees and metres, the drift plot ---
    driver.get(f"{server.url}/ui/rigs/van-042")
    _loaded(driver)
    n_versions = 2 if calibrated else 1
    assert len(_css(driver, "#versions tbody tr")) == n_versions
    diff = {r.get_attribute("data-sensor-id"): r for r in _css(driver, "#diff-table tbody tr")}
    assert set(diff) == {s.id for s in prior.sensors}
    if calibrated:
        moved = diff[lid["lidar_id"]]
        assert moved.get_attribute("data-status") == "changed"
        assert float(moved.get_attribute("data-rot-deg")) == pytest.approx(lid["delta_from_prior"]["rot_deg"],
                                                                           abs=1e-6)
        assert float(moved.get_attribute("data-trans-m")) == pytest.approx(lid["delta_from_prior"]["trans_m"],
                                                                           abs=1e-7)
        assert moved.find_element("css selector", ".rot").text == f"{lid['delta_from_prior']['rot_deg']:.4f}°"
        assert {diff[c.id].get_attribute("data-status") for c in prior.cameras} == {"unchanged"}
    chart = _one(driver, f".lidar-history[data-lidar-id='{lid['lidar_id']}'] svg[data-series='rot_deg']")
    points = chart.find_elements("css selector", "circle")
    assert [p.get_attribute("data-version") for p in points] == [str(v) for v in range(1, n_versions + 1)]
    assert float(points[0].get_attribute("data-value")) == pytest.approx(0.0, abs=1e-9)
    if calibrated:
        assert float(points[-1].get_attribute("data-value")) == pytest.approx(lid["delta_from_prior"]["rot_deg"],
                                                                              abs=1e-6)
        assert points[-1].get_attribute("class") == "from-job"
    driver.execute_script("document.getElementById('diff').scrollIntoView({block: 'start'})")
    _shot(driver, tmp_path, "rig")
    assert not _script_errors(driver)


# ---------------------------------------------------------------------------------------------------------------------
# A server with API keys: the key flow and the problems shown
# ---------------------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def keyed_server(servers, sim_log, driver):
    servers["keyed"].wait_ready()
    return servers["keyed"]


def test_api_key_flow_and_problems_in_a_browser(keyed_server, driver, sim_log: Path, rig, tmp_path: Path):
    http = httpx.Client(base_url=keyed_server.url, timeout=30, headers={"X-API-Key": ADMIN_KEY})
    assert http.post("/v1/rigs", json={"id": "van-7", "rig": h.perturbed(rig, "lidar_top", 1.0, 0.05).to_dict()}
                     ).status_code == 201
    up = http.post("/v1/uploads", content=sim_log.read_bytes(), headers={"Content-Type": "application/octet-stream"})
    job = http.post("/v1/calibration-jobs", json={"upload_id": up.json()["id"], "rig_id": "van-7"}).json()
    assert h.wait_job(http, job["id"])["state"] == "succeeded"

    # no key yet: the page says why it needs one
    driver.get(f"{keyed_server.url}/ui/")
    auth = _one(driver, "#auth:not([hidden])")
    missing = _problem_shown(driver, "#auth .problem")
    api_says = h.assert_problem(httpx.get(f"{keyed_server.url}/v1/rigs?limit=200"), 401, "unauthorized")
    assert (missing["title"], missing["detail"]) == (api_says["title"], api_says["detail"])
    _shot(driver, tmp_path, "key")
    # a wrong key is refused, and not kept
    auth.find_element("css selector", "#api-key").send_keys("not-a-key")
    auth.find_element("css selector", "button[type=submit]").click()
    _wait(driver, lambda d: "unknown API key" in _one(d, "#auth:not([hidden]) .problem-detail").text,
          what="the wrong key's refusal")
    assert driver.execute_script("return sessionStorage.getItem('calibbev.apiKey')") is None
    # the read key: the jobs page works, and the key stays for the session
    _one(driver, "#api-key").send_keys(READ_KEY)
    _one(driver, "#key-form button[type=submit]").click()
    _one(driver, f"tr[data-job-id='{job['id']}'][data-state='succeeded']")
    assert _one(driver, "#auth").get_attribute("hidden") is not None
    assert driver.execute_script("return sessionStorage.getItem('calibbev.apiKey')") == READ_KEY
    assert "API key in use" in _one(driver, "#key-state").text

    # another page of the session: no question asked; the admin-only apply is the API's 403, shown as such
    driver.get(f"{keyed_server.url}/ui/jobs/{job['id']}")
    _one(driver, "section.lidar")
    assert _one(driver, "#auth").get_attribute("hidden") is not None
    _one(driver, "#apply-result").click()
    refused = _problem_shown(driver, "#action-result .problem")
    api_says = h.assert_problem(httpx.post(f"{keyed_server.url}/v1/rigs/van-7:apply", params={"job_id": job["id"]},
                                           headers={"X-API-Key": READ_KEY}), 403, "forbidden")
    assert (refused["title"], refused["detail"], refused["status"]) == (api_says["title"], api_says["detail"], "403")
    assert http.get("/v1/rigs/van-7").json()["latest_version"] == 1

    # pages of things that do not exist show the API's problem, not a blank page
    for page, api_path in ((f"/ui/jobs/{MISSING_JOB}", f"/v1/calibration-jobs/{MISSING_JOB}"),
                           ("/ui/rigs/no-such-rig", "/v1/rigs/no-such-rig"),
                           ("/ui/jobs/not%20an%20id", "/v1/calibration-jobs/not%20an%20id")):
        driver.get(keyed_server.url + page)
        shown = _problem_shown(driver)
        api_says = httpx.get(keyed_server.url + api_path, headers={"X-API-Key": READ_KEY}).json()
        assert (shown["title"], shown["detail"], shown["code"]) == (api_says["title"], api_says["detail"],
                                                                    api_says["code"]), page
        assert shown["status"] == str(api_says["status"]) and int(shown["status"]) in (404, 422)
        if page.endswith(MISSING_JOB):
            _shot(driver, tmp_path, "problem")

    # forgetting the key asks again
    _one(driver, "#forget-key").click()
    _one(driver, "#auth:not([hidden])")
    assert driver.execute_script("return sessionStorage.getItem('calibbev.apiKey')") is None
    assert not _script_errors(driver)
