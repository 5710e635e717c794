"""The broken-input corpus: every case is a request that must get a 4xx ``application/problem+json`` answer naming
the problem, never a 5xx, and must leave the server healthy. Binary cases (damaged MCAP logs) are derived from a
log written by the project's own writer, so they stay valid as the writer changes.

``Case.status`` is the exact status expected; ``code`` the problem code where one is certain; ``needle`` a word
the detail must contain (what names the problem).
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any


@dataclass
class Case:
    name: str
    method: str
    url: str | Callable[[Any], str]
    status: int
    code: str | None = None
    needle: str | None = None
    body: bytes | Callable[[Any], bytes] | None = None
    json_body: Any = None
    headers: dict[str, str] = field(default_factory=dict)
    files: Callable[[Any], dict] | None = None
    data: Callable[[Any], dict] | None = None


OCTET = {"Content-Type": "application/octet-stream"}
JSON = {"Content-Type": "application/json"}


def _zero(b: bytes, at: float, n: int = 4096) -> bytes:
    i = int(len(b) * at)
    return b[:i] + b"\0" * n + b[i + n:]


def _flip(b: bytes, at: int) -> bytes:
    i = at % len(b)
    return b[:i] + bytes([b[i] ^ 0x20]) + b[i + 1:]


def _deep_text(depth: int) -> str:
    return '{"a": ' * depth + "1" + "}" * depth


def rig_text(ctx: Any, metadata_text: str = "{}", **over: Any) -> str:
    d = {**ctx.rig.to_dict(), "metadata": {}, **over}
    return json.dumps(d).replace('"metadata": {}', f'"metadata": {metadata_text}')


def cases() -> list[Case]:
    u = "/v1/uploads"
    c: list[Case] = []
    add = c.append
    # -- uploads: damaged and wrong logs ---------------------------------------------------------------------------
    add(Case("upload-empty", "POST", u, 422, "corrupt-file", "empty", body=b"", headers=OCTET))
    add(Case("upload-text", "POST", u, 422, "corrupt-file", "MCAP", body=b"hello world" * 10, headers=OCTET))
    add(Case("upload-rosbag", "POST", u, 422, "corrupt-file", "ROS 1", body=b"#ROSBAG V2.0\n" + b"\0" * 100,
             headers=OCTET))
    add(Case("upload-magic-only", "POST", u, 422, "corrupt-file", None, body=b"\x89MCAP0\r\n", headers=OCTET))
    add(Case("upload-half", "POST", u, 422, "corrupt-file", None, body=lambda x: x.log[:len(x.log) // 2],
             headers=OCTET))
    add(Case("upload-no-end-magic", "POST", u, 422, "corrupt-file", None, body=lambda x: x.log[:-8], headers=OCTET))
    for at in (0.25, 0.5, 0.75):
        add(Case(f"upload-zeroed-{int(at * 100)}", "POST", u, 422, "corrupt-file", "damaged",
                 body=lambda x, at=at: _zero(x.log, at), headers=OCTET))
    for at in (100, 5000, -300, -60, -20):
        add(Case(f"upload-bitflip-{at}", "POST", u, 422, "corrupt-file", None,
                 body=lambda x, at=at: _flip(x.log, at), headers=OCTET))
    add(Case("upload-junk-10", "POST", u, 422, "corrupt-file", "follow the end", body=lambda x: x.log + b"0123456789",
             headers=OCTET))
    add(Case("upload-junk-100k", "POST", u, 422, "corrupt-file", "follow the end",
             body=lambda x: x.log + bytes(range(256)) * 400, headers=OCTET))
    add(Case("upload-two-logs", "POST", u, 422, "corrupt-file", "another MCAP log", body=lambda x: x.log * 2,
             headers=OCTET))
    add(Case("upload-three-logs", "POST", u, 422, "corrupt-file", "another MCAP log", body=lambda x: x.log * 3,
             headers=OCTET))
    add(Case("upload-bad-sha-format", "POST", u, 422, "bad-input", "64 hex digits",
             body=lambda x: x.log, headers={**OCTET, "X-Content-SHA256": "xyz"}))
    add(Case("upload-wrong-sha", "POST", u, 422, "bad-input", "checksum",
             body=lambda x: x.log, headers={**OCTET, "X-Content-SHA256": "0" * 64}))
    add(Case("upload-as-json", "POST", u, 415, "unsupported-media-type", None, body=lambda x: x.log, headers=JSON))
    add(Case("upload-no-type", "POST", u, 415, "unsupported-media-type", None, body=lambda x: x.log))
    add(Case("upload-too-big", "POST", u, 413, "payload-too-large", "limit", body=b"\0" * (3 << 20), headers=OCTET))
    add(Case("upload-get-bad-id", "GET", "/v1/uploads/..%2F..%2Fetc%2Fpasswd", 404, None, None))
    add(Case("upload-get-unknown", "GET", "/v1/uploads/upl_00000000000000000000000000", 404, "not-found", None))
    add(Case("upload-inspect-bad-rig", "GET", "/v1/uploads/upl_00000000000000000000000000/inspect?rig_id=A/B", 422,
             "validation-error", None))
    # -- rigs ------------------------------------------------------------------------------------------------------
    r = "/v1/rigs"
    add(Case("rig-not-json", "POST", r, 422, "validation-error", None, body=b"{not json", headers=JSON))
    add(Case("rig-empty-body", "POST", r, 422, "validation-error", None, body=b"", headers=JSON))
    add(Case("rig-array", "POST", r, 422, "validation-error", None, body=b"[1, 2, 3]", headers=JSON))
    add(Case("rig-deep-100", "POST", r, 422, "bad-input", "nests", body=_deep_text(100).encode(), headers=JSON))
    add(Case("rig-deep-100000", "POST", r, 422, "bad-input", "nests", body=_deep_text(100_000).encode(),
             headers=JSON))
    add(Case("rig-deep-metadata-256", "POST", r, 422, "bad-input", "nests",
             body=lambda x: f'{{"id": "deep", "rig": {rig_text(x, _deep_text(256))}}}'.encode(), headers=JSON))
    add(Case("rig-nan-metadata", "POST", r, 422, "bad-input", "finite",
             body=lambda x: ('{"id": "nan", "rig": ' + rig_text(x, '{"x": NaN}') + "}").encode(), headers=JSON))
    add(Case("rig-infinity-translation", "POST", r, 422, "bad-input", "finite",
             body=lambda x: re.sub(r'"x": -?[0-9.eE+-]+', '"x": Infinity', f'{{"id": "inf", "rig": {rig_text(x)}}}',
                                   count=1).encode(), headers=JSON))
    add(Case("rig-metadata-too-big", "POST", r, 422, "bad-input", "CALIBBEV_MAX_METADATA_BYTES",
             json_body=lambda x: {"id": "big", "rig": {**x.rig.to_dict(), "metadata": {"n": "x" * 70_000}}}))
    add(Case("rig-body-too-big", "POST", r, 413, "payload-too-large", None, body=b" " * (5 << 20), headers=JSON))
    add(Case("rig-no-sensors", "POST", r, 422, None, None,
             json_body=lambda x: {"rig": {**x.rig.to_dict(), "sensors": []}}))
    add(Case("rig-duplicate-sensors", "POST", r, 422, None, "duplicate",
             json_body=lambda x: {"rig": {**x.rig.to_dict(), "sensors": x.rig.to_dict()["sensors"][:1] * 2}}))
    add(Case("rig-negative-fx", "POST", r, 422, None, None, json_body=lambda x: {"rig": json.loads(
        json.dumps(x.rig.to_dict()).replace('"fx": 51.2', '"fx": -51.2', 1))}))
    add(Case("rig-zero-quaternion", "POST", r, 422, None, None, json_body=lambda x: {"rig": _zero_quat(x)}))
    add(Case("rig-id-upper", "POST", r, 422, "validation-error", "id", json_body=lambda x: {"id": "ABC",
                                                                                             "rig": x.rig.to_dict()}))
    add(Case("rig-id-traversal", "POST", r, 422, "validation-error", "id",
             json_body=lambda x: {"id": "../etc", "rig": x.rig.to_dict()}))
    add(Case("rig-id-unicode", "POST", r, 422, "validation-error", "id",
             json_body=lambda x: {"id": "r\u00e9g\u00eele", "rig": x.rig.to_dict()}))
    add(Case("rig-id-control", "POST", r, 422, "validation-error", "id",
             json_body=lambda x: {"id": "a\u0007b", "rig": x.rig.to_dict()}))
    add(Case("rig-extra-field", "POST", r, 422, "validation-error", None,
             json_body=lambda x: {"rig": x.rig.to_dict(), "surprise": 1}))
    add(Case("rig-name-nul", "POST", r, 422, None, "NUL", json_body=lambda x: {"rig": {**x.rig.to_dict(),
                                                                                       "name": "a\u0000b"}}))
    add(Case("rig-update-missing", "PUT", "/v1/rigs/no-such-rig", 404, "not-found", None,
             json_body=lambda x: {"rig": x.rig.to_dict()}))
    add(Case("rig-update-stale", "PUT", "/v1/rigs/corpus-rig", 409, "conflict", "expected_version",
             json_body=lambda x: {"rig": x.rig.to_dict(), "expected_version": 99}))
    add(Case("rig-update-deep", "PUT", "/v1/rigs/corpus-rig", 422, "bad-input", "nests",
             body=lambda x: f'{{"rig": {rig_text(x, _deep_text(300))}}}'.encode(), headers=JSON))
    add(Case("rig-get-traversal", "GET", "/v1/rigs/..%2F..%2Fetc", 404, "not-found", None))  # no route matches
    add(Case("rig-get-nul", "GET", "/v1/rigs/a%00b", 422, "validation-error", None))
    add(Case("rig-get-bad-version", "GET", "/v1/rigs/corpus-rig?version=-1", 422, "validation-error", None))
    add(Case("rig-export-format", "GET", "/v1/rigs/corpus-rig:export?format=nope", 422, "validation-error", None))
    add(Case("rig-import-format", "POST", "/v1/rigs:import?format=nope", 422, "validation-error", None,
             body=b"x", headers=OCTET))
    add(Case("rig-import-tf-garbage", "POST", "/v1/rigs:import?format=tf_static&rig_id=imp", 422, None, None,
             body=b"garbage", headers=OCTET))
    add(Case("rig-import-kalibr-no-base", "POST", "/v1/rigs:import?format=kalibr&rig_id=newrig", 422, "bad-input",
             "rig_id", body=b"cam0: {}\n", headers=OCTET))
    add(Case("rig-import-yaml-deep", "POST", "/v1/rigs:import?format=kalibr&rig_id=corpus-rig", 422, None, None,
             body=b"cam0: " + b"[" * 50_000 + b"]" * 50_000 + b"\n", headers=OCTET))
    add(Case("rig-import-urdf-garbage", "POST", "/v1/rigs:import?format=urdf&rig_id=imp2", 422, None, None,
             body=b"<robot><link", headers=OCTET))
    add(Case("rig-import-urdf-laughs", "POST", "/v1/rigs:import?format=urdf&rig_id=imp3", 422, None, None,
             body=_laughs(), headers=OCTET))
    add(Case("rig-import-calibbev-deep", "POST", "/v1/rigs:import?format=calibbev&rig_id=imp4", 422, None, "nest",
             body=lambda x: rig_text(x, _deep_text(2000)).encode(), headers=OCTET))
    add(Case("rig-import-not-utf8", "POST", "/v1/rigs:import?format=tf_static&rig_id=imp5", 422, None, None,
             body=b"\xff\xfe\xfa" * 10, headers=OCTET))
    # -- jobs ------------------------------------------------------------------------------------------------------
    j = "/v1/calibration-jobs"
    add(Case("job-unknown-upload", "POST", j, 404, "not-found", None,
             json_body=lambda x: {"upload_id": "upl_00000000000000000000000000", "rig": x.rig.to_dict()}))
    add(Case("job-bad-upload-id", "POST", j, 404, "not-found", None,
             json_body=lambda x: {"upload_id": "../../x", "rig": x.rig.to_dict()}))
    add(Case("job-rig-and-rig-id", "POST", j, 422, "validation-error", None,
             json_body=lambda x: {"upload_id": x.upload_id, "rig": x.rig.to_dict(), "rig_id": "corpus-rig"}))
    add(Case("job-no-rig", "POST", j, 422, "validation-error", None, json_body=lambda x: {"upload_id": x.upload_id}))
    add(Case("job-max-frames-0", "POST", j, 422, "validation-error", "max_frames",
             json_body=lambda x: {"upload_id": x.upload_id, "rig_id": "corpus-rig", "max_frames": 0}))
    add(Case("job-max-frames-huge", "POST", j, 422, None, "max_frames",
             json_body=lambda x: {"upload_id": x.upload_id, "rig_id": "corpus-rig", "max_frames": 10 ** 9}))
    add(Case("job-window-backwards", "POST", j, 422, "validation-error", "end_ns",
             json_body=lambda x: {"upload_id": x.upload_id, "rig_id": "corpus-rig", "start_ns": 10, "end_ns": 5}))
    add(Case("job-unknown-lidar", "POST", j, 422, "bad-input", "lidar_ids",
             json_body=lambda x: {"upload_id": x.upload_id, "rig_id": "corpus-rig", "lidar_ids": ["nope"]}))
    add(Case("job-inline-deep-metadata", "POST", j, 422, "bad-input", "nests",
             body=lambda x: f'{{"upload_id": "{x.upload_id}", "rig": {rig_text(x, _deep_text(256))}}}'.encode(),
             headers=JSON))
    add(Case("job-nan-option", "POST", j, 422, "bad-input", "finite",
             body=lambda x: f'{{"upload_id": "{x.upload_id}", "rig_id": "corpus-rig", "tolerance_ns": NaN}}'
             .encode(), headers=JSON))
    add(Case("job-idempotency-long", "POST", j, 422, "validation-error", None,
             json_body=lambda x: {"upload_id": x.upload_id, "rig_id": "corpus-rig"},
             headers={"Idempotency-Key": "k" * 300}))
    add(Case("job-frames-no-files", "POST", j + ":frames", 422, "validation-error", None,
             data=lambda x: {"rig": json.dumps(x.rig.to_dict())}))
    add(Case("job-frames-bad-name", "POST", j + ":frames", 422, None, None,
             data=lambda x: {"rig": json.dumps(x.rig.to_dict())},
             files=lambda x: {"files": ("not-a-frame-name.png", b"x", "image/png")}))
    add(Case("job-frames-bad-image", "POST", j + ":frames", 422, None, None,
             data=lambda x: {"rig": json.dumps(x.rig.to_dict())},
             files=lambda x: {"files": ("cam_front__0.png", b"not a png", "image/png")}))
    add(Case("job-frames-rig-not-json", "POST", j + ":frames", 422, None, None, data=lambda x: {"rig": "{nope"},
             files=lambda x: {"files": ("cam_front__0.png", b"x", "image/png")}))
    add(Case("job-frames-rig-deep", "POST", j + ":frames", 422, "bad-input", "nests",
             data=lambda x: {"rig": rig_text(x, _deep_text(5000))},
             files=lambda x: {"files": ("cam_front__0.png", b"x", "image/png")}))
    add(Case("job-frames-nan-cloud", "POST", j + ":frames", 422, None, None,
             data=lambda x: {"rig": json.dumps(x.rig.to_dict())},
             files=lambda x: {"files": ("lidar_top__0.bin", b"\0\0\xc0\x7f" * 16, "application/octet-stream")}))
    add(Case("job-get-traversal", "GET", "/v1/calibration-jobs/..%2F..%2Fetc", 404, "not-found", None))
    add(Case("job-get-unknown", "GET", "/v1/calibration-jobs/job_00000000000000000000000000", 404, "not-found", None))
    add(Case("job-artifact-traversal", "GET",
             "/v1/calibration-jobs/job_00000000000000000000000000/artifacts/..%2F..%2Fcalibbev.db", 404, None, None))
    add(Case("job-list-bad-state", "GET", "/v1/calibration-jobs?state=bogus", 422, "validation-error", None))
    add(Case("job-list-limit-0", "GET", "/v1/calibration-jobs?limit=0", 422, "validation-error", None))
    add(Case("job-list-forged-cursor", "GET", "/v1/calibration-jobs?cursor=Zm9yZ2Vk", 422, "bad-input", "cursor"))
    add(Case("job-cancel-unknown", "POST", "/v1/calibration-jobs/job_00000000000000000000000000:cancel", 404,
             "not-found", None))
    # -- transport -------------------------------------------------------------------------------------------------
    add(Case("url-too-long", "GET", "/v1/rigs?cursor=" + "a" * 10_000, 414, "uri-too-long", None))
    add(Case("headers-too-big", "GET", "/v1/rigs", 431, "header-too-large", None,
             headers={f"x-pad-{i}": "v" * 1000 for i in range(14)}))
    add(Case("unknown-route", "GET", "/v2/nothing", 404, "not-found", None))
    add(Case("method-not-allowed", "PATCH", "/v1/rigs", 405, "method-not-allowed", None))
    return c


def _zero_quat(x: Any) -> dict:
    d = x.rig.to_dict()
    s = d["sensors"][0]["extrinsic"]["rotation"]
    s.update(qw=0.0, qx=0.0, qy=0.0, qz=0.0)
    return d


def _laughs() -> bytes:
    ents = "".join(f'<!ENTITY l{i} "{f"&l{i - 1};" * 10 if i else "lol"}">' for i in range(10))
    return f'<?xml version="1.0"?><!DOCTYPE r [{ents}]><robot name="&l9;"></robot>'.encode()
