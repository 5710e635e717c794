"""The rig registry: named rigs with immutable, numbered versions and their provenance."""

from __future__ import annotations

import hashlib
import inspect
import json
from typing import Any

from sqlalchemy import delete, select
from sqlalchemy.exc import IntegrityError

from calibbev.errors import BadInputError, ConflictError, NotFoundError
from calibbev.rig import Rig
from service.db.database import Database
from service.db.models import RigRow, RigVersionRow
from service.db.pagination import keyset_page
from service.db.types import utcnow
from service.ids import new_id
from service.schemas.rigs import RigList, RigPublic, RigSummary, RigVersionList, RigVersionSummary

#: Media types and file extensions of exported formats.
EXPORT_MEDIA = {"calibbev": ("application/json", "json"), "tf_static": ("application/json", "json"),
                "urdf": ("application/xml", "urdf"), "nuscenes": ("application/json", "json"),
                "kalibr": ("application/yaml", "yaml"), "autoware": ("application/yaml", "yaml"),
                "koide": ("application/json", "json")}


def rig_sha256(rig: Rig) -> str:
    """SHA-256 of the canonical JSON of a rig (sorted keys, no whitespace)."""
    return hashlib.sha256(json.dumps(rig.to_dict(), sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def _check_storable(rig: Rig) -> None:
    """Text the database stores in columns must be free of NUL (PostgreSQL refuses it in text)."""
    if "\x00" in rig.name:
        raise BadInputError("rig.name must not contain NUL characters")


def json_depth(value: Any) -> int:
    """Nesting depth of a JSON-like value (a scalar is 0, ``{}`` / ``[]`` 1), walked without recursion."""
    deepest = 0
    stack: list[tuple[Any, int]] = [(value, 0)]
    while stack:
        v, d = stack.pop()
        if isinstance(v, dict):
            d += 1
            stack.extend((x, d) for x in v.values())
        elif isinstance(v, (list, tuple)):
            d += 1
            stack.extend((x, d) for x in v)
        deepest = max(deepest, d)
    return deepest


def check_rig_limits(rig: Rig, settings: Any) -> None:
    """A rig's free-form ``metadata`` within the server's limits: nesting at most ``max_json_depth``, compact JSON
    at most ``max_metadata_bytes``, finite numbers only (422, naming the field). Every way a rig comes in (create,
    update, import, inline job rigs, multipart rigs) passes here before anything stores or serialises it."""
    limit = settings.max_json_depth
    depth = json_depth(rig.metadata)
    if depth > limit:
        raise BadInputError(f"rig.metadata nests {depth} levels deep, over the limit of {limit} "
                            "(CALIBBEV_MAX_JSON_DEPTH)",
                            detail={"errors": [{"field": "rig.metadata", "message": f"nests deeper than {limit}",
                                                "type": "too_deep"}]})
    try:
        size = len(json.dumps(rig.metadata, separators=(",", ":"), allow_nan=False).encode())
    except ValueError:
        raise BadInputError("rig.metadata holds a number that is not finite (NaN or infinity)",
                            detail={"errors": [{"field": "rig.metadata", "message": "non-finite number",
                                                "type": "finite_number"}]}) from None
    except (TypeError, RecursionError):
        raise BadInputError("rig.metadata is not plain JSON data") from None
    if size > settings.max_metadata_bytes:
        raise BadInputError(f"rig.metadata is {size} bytes as JSON, over the limit of {settings.max_metadata_bytes} "
                            "(CALIBBEV_MAX_METADATA_BYTES)",
                            detail={"errors": [{"field": "rig.metadata", "message": "too large", "type": "too_large"}]})


def _version_summary(v: RigVersionRow) -> dict[str, Any]:
    return {"rig_id": v.rig_id, "version": v.version, "name": str(v.rig_json.get("name", "")), "sha256": v.sha256,
            "created_at": v.created_at,
            "source": v.source, "source_job_id": v.source_job_id, "base_version": v.base_version,
            "created_by": v.created_by}


class RigRegistry:
    def __init__(self, db: Database, settings: Any = None) -> None:
        self.db = db
        self.settings = settings

    def check(self, rig: Rig) -> None:
        """The server's input limits on a rig (see :func:`check_rig_limits`; nothing without settings)."""
        _check_storable(rig)
        if self.settings is not None:
            check_rig_limits(rig, self.settings)

    # -- reads ---------------------------------------------------------------------------------------------------------

    def list(self, limit: int, cursor: str | None = None) -> RigList:
        with self.db.read() as s:
            rows, next_cursor = keyset_page(s, select(RigRow), RigRow.id, direction="asc", limit=limit, cursor=cursor)
        items = [RigSummary(id=r.id, name=r.name, latest_version=r.latest_version, created_at=r.created_at,
                            updated_at=r.updated_at) for r in rows]
        return RigList(items=items, next_cursor=next_cursor)

    def get(self, rig_id: str, version: int | None = None) -> RigPublic:
        with self.db.read() as s:
            row = self._row(s, rig_id)
            v = self._version(s, row, version)
            return RigPublic(**_version_summary(v), latest_version=row.latest_version,
                             rig=Rig.parse(v.rig_json))

    def versions(self, rig_id: str) -> RigVersionList:
        with self.db.read() as s:
            self._row(s, rig_id)
            vs = s.scalars(select(RigVersionRow).where(RigVersionRow.rig_id == rig_id)
                           .order_by(RigVersionRow.version)).all()
            return RigVersionList(items=[RigVersionSummary(**_version_summary(v)) for v in vs])

    def exists(self, rig_id: str) -> bool:
        with self.db.read() as s:
            return s.get(RigRow, rig_id) is not None

    def load(self, rig_id: str, version: int | None = None) -> tuple[Rig, int]:
        """The :class:`Rig` of a version (default: the latest) and that version's number."""
        with self.db.read() as s:
            row = self._row(s, rig_id)
            v = self._version(s, row, version)
            return Rig.parse(v.rig_json), v.version

    # -- writes --------------------------------------------------------------------------------------------------------

    def create(self, rig: Rig, rig_id: str | None = None, *, source: str = "api", created_by: str | None = None
               ) -> RigPublic:
        self.check(rig)
        rid = rig_id or new_id("rig").lower()
        now = utcnow()
        try:
            with self.db.write() as s:
                if s.get(RigRow, rid) is not None:
                    raise ConflictError(f"rig {rid!r} already exists; PUT /v1/rigs/{rid} adds a version")
                s.add(RigRow(id=rid, name=rig.name, latest_version=1, created_at=now, updated_at=now))
                s.flush()
                s.add(RigVersionRow(rig_id=rid, version=1, rig_json=rig.to_dict(), sha256=rig_sha256(rig),
                                    created_at=now, source=source, created_by=created_by))
        except IntegrityError:
            raise ConflictError(f"rig {rid!r} already exists") from None
        return self.get(rid)

    def add_version(self, rig_id: str, rig: Rig, *, expected_version: int | None = None, source: str = "api",
                    source_job_id: str | None = None, base_version: int | None = None,
                    created_by: str | None = None) -> RigPublic:
        """A new version (latest + 1). ``expected_version`` makes it conditional (409 if the latest differs)."""
        self.check(rig)
        now = utcnow()
        try:
            with self.db.write() as s:
                row = s.scalars(select(RigRow).where(RigRow.id == rig_id).with_for_update()).first()
                if row is None:
                    raise NotFoundError(f"no rig {rig_id!r}")
                if expected_version is not None and row.latest_version != expected_version:
                    raise ConflictError(f"rig {rig_id!r} is at version {row.latest_version}, not "
                                        f"{expected_version} (expected_version)")
                n = row.latest_version + 1
                s.add(RigVersionRow(rig_id=rig_id, version=n, rig_json=rig.to_dict(), sha256=rig_sha256(rig),
                                    created_at=now, source=source, source_job_id=source_job_id,
                                    base_version=base_version if base_version is not None else row.latest_version,
                                    created_by=created_by))
                row.latest_version = n
                row.name = rig.name
                row.updated_at = now
        except IntegrityError:
            raise ConflictError(f"rig {rig_id!r} was updated concurrently; retry") from None
        return self.get(rig_id, n)

    def delete(self, rig_id: str) -> None:
        with self.db.write() as s:
            self._row(s, rig_id)
            s.execute(delete(RigVersionRow).where(RigVersionRow.rig_id == rig_id))
            s.execute(delete(RigRow).where(RigRow.id == rig_id))

    # -- formats -------------------------------------------------------------------------------------------------------

    def export(self, rig_id: str, fmt: str, version: int | None = None) -> tuple[str, str, str]:
        """``(text, media type, file name)`` of a rig version in ``fmt``."""
        from calibbev.rig_formats import export_rig, get_format

        get_format(fmt)
        rig, n = self.load(rig_id, version)
        media, ext = EXPORT_MEDIA.get(fmt, ("text/plain", "txt"))
        return export_rig(rig, fmt), media, f"{rig_id}-v{n}.{fmt}.{ext}"

    def parse_import(self, text: bytes, fmt: str, *, base_rig: Rig | None = None, name: str | None = None) -> Rig:
        """A rig read from ``text`` in ``fmt``. ``base_rig`` goes to the formats that update an existing rig (kalibr,
        autoware, koide) and tells tf_static which frames are cameras and LiDARs (and their intrinsics); ``name``
        goes to the formats that name the rig they create."""
        from calibbev.rig_formats import get_format, import_rig

        reader = get_format(fmt).import_
        opts: dict[str, Any] = {}
        params = inspect.signature(reader).parameters if reader is not None else {}
        if "base_rig" in params:
            if base_rig is None:
                raise BadInputError(f"importing {fmt!r} updates an existing rig: give rig_id (the rig to update) "
                                    "or base_rig_id")
            opts["base_rig"] = base_rig
        if "sensor_types" in params and base_rig is not None:  # tf_static: which frames are sensors, and intrinsics
            opts["sensor_types"] = {x.frame_id: x.type for x in base_rig.sensors}
            opts["intrinsics"] = {x.frame_id: x.intrinsics for x in base_rig.cameras}
            opts["base_frame"] = base_rig.base_frame
        if name is not None and "name" in params:
            opts["name"] = name
        try:
            return import_rig(text, fmt, **opts)
        except UnicodeDecodeError:
            raise BadInputError(f"the {fmt} file is not UTF-8 text") from None
        except RecursionError:
            raise BadInputError(f"the {fmt} file nests too deeply to be read") from None

    # -- job results ---------------------------------------------------------------------------------------------------

    def apply_result(self, rig_id: str, job_id: str, result: dict[str, Any], *, created_by: str | None = None
                     ) -> RigPublic:
        """A new version of ``rig_id`` whose calibrated LiDARs take the job's estimates (``calibbev.engine.
        apply_result``: confirmed and inconclusive ones keep their pose; 409 when none was calibrated)."""
        from calibbev.engine.calibrate import apply_result
        from calibbev.results import CalibrationResult

        rig, base = self.load(rig_id)
        try:
            rig = apply_result(rig, CalibrationResult.model_validate(result))
        except NotFoundError as exc:  # the job's LiDAR is not in this rig: the request conflicts with the rig
            raise ConflictError(f"job {job_id}: {exc.message} (version {base})") from None
        return self.add_version(rig_id, rig, source="job", source_job_id=job_id, base_version=base,
                                created_by=created_by)

    # -- helpers -------------------------------------------------------------------------------------------------------

    @staticmethod
    def _row(s: Any, rig_id: str) -> RigRow:
        row = s.get(RigRow, rig_id)
        if row is None:
            raise NotFoundError(f"no rig {rig_id!r}")
        return row

    @staticmethod
    def _version(s: Any, row: RigRow, version: int | None) -> RigVersionRow:
        n = row.latest_version if version is None else version
        v = s.get(RigVersionRow, (row.id, n))
        if v is None:
            raise NotFoundError(f"rig {row.id!r} has no version {n} (latest: {row.latest_version})")
        return v
