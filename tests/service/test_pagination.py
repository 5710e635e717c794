"""Keyset pagination (service.db.pagination.keyset_page): both directions, caller filters, the last page, cursors."""

from __future__ import annotations

import base64
import json
import random

import pytest
from sqlalchemy import select

from calibbev.errors import BadInputError
from service.db.database import Database
from service.db.models import RigRow, UploadRow
from service.db.pagination import keyset_page
from service.ids import BAD_CURSOR, encode_cursor
from tests.service import helpers as h

RIG_IDS = [f"rig_{i:02d}" for i in range(7)]
UPLOAD_IDS = [f"upl_{i:02d}" for i in range(8)]
READY = [u for i, u in enumerate(UPLOAD_IDS) if i % 3 != 1]  # upl_01, upl_04, upl_07 are still 'receiving'


@pytest.fixture(scope="module")
def db(tmp_path_factory: pytest.TempPathFactory) -> Database:
    db = Database(f"sqlite:///{tmp_path_factory.mktemp('pages') / 'pages.db'}")
    db.migrate()
    rng = random.Random(3)
    rigs, uploads = RIG_IDS[:], UPLOAD_IDS[:]
    rng.shuffle(rigs)  # insertion order must not matter: the order is by id
    rng.shuffle(uploads)
    with db.write() as s:
        for rid in rigs:
            s.add(RigRow(id=rid, name=rid, latest_version=1))
        for uid in uploads:
            s.add(UploadRow(id=uid, content_type="application/octet-stream",
                            status="receiving" if uid not in READY else "ready"))
    return db


def raw_cursor(data: object) -> str:
    """A cursor made by hand the way the API has always made them (base64url of compact sorted JSON, unpadded)."""
    raw = json.dumps(data, separators=(",", ":"), sort_keys=True).encode()
    return base64.urlsafe_b64encode(raw).decode().rstrip("=")


def pages(db: Database, query, column, direction: str, limit: int) -> list[tuple[list[str], str | None]]:
    out: list[tuple[list[str], str | None]] = []
    cursor = None
    while True:
        with db.read() as s:
            rows, cursor = keyset_page(s, query, column, direction=direction, limit=limit, cursor=cursor)
        out.append(([r.id for r in rows], cursor))
        if cursor is None:
            return out
        assert len(out) < 20, "pagination does not end"


def test_ascending_pages_with_after_cursors(db: Database):
    got = pages(db, select(RigRow), RigRow.id, "asc", 3)
    assert [ids for ids, _ in got] == [RIG_IDS[0:3], RIG_IDS[3:6], RIG_IDS[6:7]]
    # The cursors are exactly the ones the API has always returned, so old cursors stay valid.
    assert [c for _, c in got] == [raw_cursor({"after": "rig_02"}), raw_cursor({"after": "rig_05"}), None]


def test_descending_pages_with_before_cursors_and_caller_filters(db: Database):
    got = pages(db, select(UploadRow).where(UploadRow.status == "ready"), UploadRow.id, "desc", 2)
    newest_first = sorted(READY, reverse=True)
    assert [ids for ids, _ in got] == [newest_first[0:2], newest_first[2:4], newest_first[4:5]]
    assert [c for _, c in got] == [raw_cursor({"before": newest_first[1]}), raw_cursor({"before": newest_first[3]}),
                                   None]


def test_a_full_last_page_has_no_cursor(db: Database):
    # 8 uploads in pages of 4: the second page is full and is the last one, so no cursor to an empty third page.
    got = pages(db, select(UploadRow), UploadRow.id, "desc", 4)
    assert [ids for ids, _ in got] == [sorted(UPLOAD_IDS, reverse=True)[:4], sorted(UPLOAD_IDS, reverse=True)[4:]]
    assert got[-1][1] is None
    with db.read() as s:  # one page holding everything: no cursor either
        rows, cursor = keyset_page(s, select(RigRow), RigRow.id, direction="asc", limit=len(RIG_IDS), cursor=None)
    assert [r.id for r in rows] == RIG_IDS and cursor is None


def test_empty_results_and_empty_cursor(db: Database):
    with db.read() as s:
        assert keyset_page(s, select(RigRow).where(RigRow.id == "nope"), RigRow.id, direction="asc", limit=5,
                           cursor=None) == ([], None)
        rows, _ = keyset_page(s, select(RigRow), RigRow.id, direction="asc", limit=2, cursor="")
        assert [r.id for r in rows] == RIG_IDS[:2]  # "" is the first page, as ?cursor= always was
        rows, cursor = keyset_page(s, select(RigRow), RigRow.id, direction="asc", limit=2,
                                   cursor=raw_cursor({"after": RIG_IDS[-1]}))
        assert (rows, cursor) == ([], None)


def test_a_cursor_resumes_from_any_id(db: Database):
    with db.read() as s:
        rows, _ = keyset_page(s, select(RigRow), RigRow.id, direction="asc", limit=10,
                              cursor=raw_cursor({"after": "rig_03"}))
        assert [r.id for r in rows] == RIG_IDS[4:]
        rows, _ = keyset_page(s, select(UploadRow), UploadRow.id, direction="desc", limit=10,
                              cursor=raw_cursor({"before": "upl_03"}))
        assert [r.id for r in rows] == ["upl_02", "upl_01", "upl_00"]


BAD = {
    "garbage": "garbage!",
    "not-base64-json": "bm90IGpzb24",  # "not json"
    "a-list": raw_cursor(["rig_01"]),
    "a-number-id": raw_cursor({"after": 5, "before": 5}),
    "null-id": raw_cursor({"after": None, "before": None}),
    "empty-object": raw_cursor({}),
}


@pytest.mark.parametrize("direction", ["asc", "desc"])
@pytest.mark.parametrize("cursor", list(BAD.values()), ids=list(BAD))
def test_forged_cursors_are_bad_input(db: Database, direction: str, cursor: str):
    with db.read() as s, pytest.raises(BadInputError) as e:
        keyset_page(s, select(RigRow), RigRow.id, direction=direction, limit=2, cursor=cursor)  # type: ignore[arg-type]
    assert e.value.message == BAD_CURSOR == "cursor: not a cursor returned by this API"
    assert e.value.code == "bad-input"


def test_a_cursor_of_the_other_direction_is_refused(db: Database):
    with db.read() as s:
        with pytest.raises(BadInputError, match="not a cursor returned by this API"):
            keyset_page(s, select(RigRow), RigRow.id, direction="asc", limit=2, cursor=encode_cursor({"before": "x"}))
        with pytest.raises(BadInputError, match="not a cursor returned by this API"):
            keyset_page(s, select(UploadRow), UploadRow.id, direction="desc", limit=2,
                        cursor=encode_cursor({"after": "x"}))


def test_an_unknown_direction_is_a_programming_error(db: Database):
    with db.read() as s, pytest.raises(ValueError, match="direction"):
        keyset_page(s, select(RigRow), RigRow.id, direction="up", limit=2, cursor=None)  # type: ignore[arg-type]


# ----------------------------------------------------------------------------------------------------------------------
# Through the API: the three lists answer a bad cursor with 422 bad-input, as before
# ----------------------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory):
    with h.app_client(h.settings(tmp_path_factory.mktemp("pages-api"), embedded_worker=False)) as c:
        yield c


LISTS = ["/v1/rigs", "/v1/uploads", "/v1/calibration-jobs"]


@pytest.mark.parametrize("path", LISTS)
@pytest.mark.parametrize("cursor", [BAD["garbage"], BAD["a-list"], BAD["a-number-id"], BAD["empty-object"]],
                         ids=["garbage", "a-list", "a-number-id", "empty-object"])
def test_api_refuses_forged_cursors(client, path: str, cursor: str):
    body = h.assert_problem(client.get(path, params={"cursor": cursor}), 422, "bad-input")
    assert body["detail"] == BAD_CURSOR


@pytest.mark.parametrize(("path", "foreign"), [
    ("/v1/rigs", {"before": "upl_01JF3Q1M8T0ZC6Y2V4N7R9K5PB"}),  # an upload list's cursor on the rig list
    ("/v1/rigs", {"before": "job_01JF3Q1M8T0ZC6Y2V4N7R9K5PB"}),  # a job list's cursor on the rig list
    ("/v1/uploads", {"after": "rig_01jf3q1m8t0zc6y2v4n7r9k5pb"}),  # a rig list's cursor on the upload list
    ("/v1/calibration-jobs", {"after": "rig_01jf3q1m8t0zc6y2v4n7r9k5pb"}),  # ... and on the job list
    ("/v1/calibration-jobs", {"before": "upl_01JF3Q1M8T0ZC6Y2V4N7R9K5PB"}),  # an upload cursor on the job list
    ("/v1/uploads", {"before": "job_01JF3Q1M8T0ZC6Y2V4N7R9K5PB"}),  # a job cursor on the upload list
])
def test_api_refuses_another_lists_cursor(client, path: str, foreign: dict[str, str]):
    h.assert_problem(client.get(path, params={"cursor": encode_cursor(foreign)}), 422, "bad-input")


def test_api_pages_with_the_helpers_cursors(client, rig):
    made = [client.post("/v1/rigs", json={"id": f"page-{i}", "rig": rig.to_dict()}).json()["rig_id"] for i in range(3)]
    first = client.get("/v1/rigs", params={"limit": 2}).json()
    assert [r["id"] for r in first["items"]] == made[:2] and first["next_cursor"] == raw_cursor({"after": made[1]})
    last = client.get("/v1/rigs", params={"limit": 2, "cursor": first["next_cursor"]}).json()
    assert [r["id"] for r in last["items"]] == made[2:] and last["next_cursor"] is None
