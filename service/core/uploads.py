"""MCAP uploads: streamed to disk with a size limit and SHA-256, validated, addressed by generated id only.

The body is written to ``<data_dir>/tmp/<id>.part`` as it arrives (never held in memory); chunks are gathered into
1 MiB blocks and written and hashed in a worker thread, so the event loop never blocks on the disk. Once complete the
file is opened as MCAP (:func:`calibbev.data.mcap_log.open_log` + ``inventory()``): a truncated or corrupt log, or
one with no messages, is refused with a 4xx and deleted. Only then is it moved to ``<data_dir>/uploads/<id>.mcap``
and marked ``ready``.
"""

from __future__ import annotations

import hashlib
import logging
import os
import re
import warnings
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import anyio
from anyio import to_thread
from sqlalchemy import select

from calibbev.errors import BadInputError, ConflictError, CorruptFileError, InsufficientDataError, NotFoundError
from service.db.database import Database
from service.db.models import JobRow, UploadRow
from service.db.pagination import keyset_page
from service.db.types import utcnow
from service.errors import PayloadTooLargeError
from service.ids import is_id, new_id
from service.schemas.uploads import InventoryPublic, UploadInspection, UploadList, UploadPublic
from service.settings import Settings

log = logging.getLogger("calibbev.service.uploads")

BLOCK = 1 << 20
_SHA256_RE = re.compile(r"^[0-9a-fA-F]{64}$")
_UNSAFE = re.compile(r"[\x00-\x1f\x7f/\\]")


def clean_filename(name: str | None) -> str | None:
    """A client-supplied file name reduced to harmless metadata (never used as a path)."""
    if not name:
        return None
    name = _UNSAFE.sub("_", name.rsplit("/", 1)[-1].rsplit("\\", 1)[-1]).strip()
    return name[:255] or None


def public_inventory(inv: dict[str, Any]) -> dict[str, Any]:
    """An inventory dict without the server-side path."""
    return {k: v for k, v in inv.items() if k != "path"}


def _to_public(row: UploadRow) -> UploadPublic:
    inv = InventoryPublic.model_validate(row.inventory) if row.inventory else None
    return UploadPublic(id=row.id, filename=row.filename, content_type=row.content_type, size_bytes=row.size_bytes,
                        sha256=row.sha256, status=row.status, created_at=row.created_at,  # type: ignore[arg-type]
                        inventory=inv)


class UploadStore:
    def __init__(self, db: Database, settings: Settings) -> None:
        self.db = db
        self.settings = settings
        self.dir = settings.data_dir / "uploads"
        self.tmp = settings.data_dir / "tmp"
        self.dir.mkdir(parents=True, exist_ok=True)
        self.tmp.mkdir(parents=True, exist_ok=True)

    def path(self, upload_id: str) -> Path:
        """The file of an upload. Only generated ids map to paths, so no request can name another file."""
        if not is_id(upload_id, "upl"):
            raise NotFoundError(f"no upload {upload_id!r}")
        return self.dir / f"{upload_id}.mcap"

    def mcap_limits(self) -> Any:
        from calibbev.data.mcap_decode import McapLimits

        s = self.settings
        return McapLimits(max_image_width=s.max_image_side, max_image_height=s.max_image_side, max_points=s.max_points)

    # -- receive -------------------------------------------------------------------------------------------------------

    async def receive(self, chunks: AsyncIterator[bytes], *, content_type: str, filename: str | None,
                      expected_sha256: str | None, created_by: str | None,
                      on_bytes: Any = None) -> UploadPublic:
        """Stream ``chunks`` to disk, validate, and register the upload. Raises 413 over the limit, 422 for a
        checksum mismatch or a file that is not a readable MCAP log (the file is deleted in every failure)."""
        if expected_sha256 is not None and not _SHA256_RE.match(expected_sha256):
            raise BadInputError("X-Content-SHA256 must be 64 hex digits")
        upload_id = new_id("upl")
        limit = self.settings.max_upload_bytes
        part = self.tmp / f"{upload_id}.part"
        row = UploadRow(id=upload_id, filename=clean_filename(filename), content_type=content_type, size_bytes=0,
                        status="receiving", created_at=utcnow(), created_by=created_by)
        await to_thread.run_sync(self._insert, row)
        digest = hashlib.sha256()
        size = 0
        try:
            f = await to_thread.run_sync(lambda: open(part, "wb"))
            try:
                block: list[bytes] = []
                pending = 0
                async for chunk in chunks:
                    if not chunk:
                        continue
                    size += len(chunk)
                    if size > limit:
                        raise PayloadTooLargeError(f"upload is over the limit of {limit} bytes "
                                                   "(CALIBBEV_MAX_UPLOAD_BYTES)")
                    block.append(chunk)
                    pending += len(chunk)
                    if pending >= BLOCK:
                        await to_thread.run_sync(_write_block, f, digest, block)
                        if on_bytes is not None:
                            on_bytes(pending)
                        block, pending = [], 0
                if block:
                    await to_thread.run_sync(_write_block, f, digest, block)
                    if on_bytes is not None:
                        on_bytes(pending)
            finally:
                await to_thread.run_sync(f.close)
            sha = digest.hexdigest()
            if expected_sha256 is not None and sha != expected_sha256.lower():
                raise BadInputError(f"checksum mismatch: the body's SHA-256 is {sha}, X-Content-SHA256 says "
                                    f"{expected_sha256.lower()}")
            if size == 0:
                raise CorruptFileError("empty upload: the body has no bytes")
            inventory = await to_thread.run_sync(self._validate, part)
            final = self.path(upload_id)
            await to_thread.run_sync(os.replace, part, final)
        except BaseException:
            with anyio.CancelScope(shield=True):
                await to_thread.run_sync(self._discard, upload_id, part)
            raise
        return await to_thread.run_sync(self._mark_ready, upload_id, size, sha, inventory)

    def _insert(self, row: UploadRow) -> None:
        with self.db.write() as s:
            s.add(row)

    def _mark_ready(self, upload_id: str, size: int, sha: str, inventory: dict[str, Any]) -> UploadPublic:
        with self.db.write() as s:
            row = s.get(UploadRow, upload_id)
            assert row is not None
            row.size_bytes, row.sha256, row.status, row.inventory = size, sha, "ready", inventory
        return self.get(upload_id)

    def _validate(self, path: Path) -> dict[str, Any]:
        from calibbev.data.mcap_log import McapSalvageWarning, open_log

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", McapSalvageWarning)
            inv = open_log(path, limits=self.mcap_limits()).inventory()
        if not inv.complete:
            damage = "; ".join(inv.warnings) or "the file is damaged"
            raise CorruptFileError(f"the upload is not a complete MCAP log: {damage}")
        if inv.message_count == 0:
            raise InsufficientDataError("the MCAP log holds no messages")
        return public_inventory(inv.to_dict())

    def _discard(self, upload_id: str, part: Path) -> None:
        part.unlink(missing_ok=True)
        try:
            with self.db.write() as s:
                row = s.get(UploadRow, upload_id)
                if row is not None and row.status != "ready":
                    s.delete(row)
        except Exception as exc:  # cleanup must not mask the original error
            log.warning("could not remove the failed upload %s: %s", upload_id, exc)

    def sweep_stale(self) -> int:
        """Remove ``receiving`` rows and partial files left by a crash (called at start)."""
        with self.db.write() as s:
            rows = list(s.scalars(select(UploadRow).where(UploadRow.status == "receiving")))
            for r in rows:
                s.delete(r)
        for p in self.tmp.glob("*.part"):
            p.unlink(missing_ok=True)
        return len(rows)

    # -- read / delete -------------------------------------------------------------------------------------------------

    def get(self, upload_id: str) -> UploadPublic:
        with self.db.read() as s:
            row = s.get(UploadRow, upload_id)
            if row is None:
                raise NotFoundError(f"no upload {upload_id!r}")
            return _to_public(row)

    def require_ready(self, upload_id: str) -> Path:
        up = self.get(upload_id)
        if up.status != "ready":
            raise ConflictError(f"upload {upload_id} is still {up.status}")
        return self.path(upload_id)

    def list(self, limit: int, cursor: str | None = None) -> UploadList:
        q = select(UploadRow).where(UploadRow.status == "ready")
        with self.db.read() as s:
            rows, next_cursor = keyset_page(s, q, UploadRow.id, direction="desc", limit=limit, cursor=cursor,
                                            id_prefix="upl")
        return UploadList(items=[_to_public(r) for r in rows], next_cursor=next_cursor)

    def delete(self, upload_id: str) -> None:
        with self.db.write() as s:
            row = s.get(UploadRow, upload_id)
            if row is None:
                raise NotFoundError(f"no upload {upload_id!r}")
            busy = s.scalars(select(JobRow.id).where(JobRow.upload_id == upload_id,
                                                     JobRow.state.in_(("queued", "running"))).limit(1)).first()
            if busy is not None:
                raise ConflictError(f"upload {upload_id} is used by job {busy}, which has not finished")
            s.delete(row)  # finished jobs keep their result; their upload_id becomes null
        self.path(upload_id).unlink(missing_ok=True)

    # -- inspect -------------------------------------------------------------------------------------------------------

    def inspect(self, upload_id: str, rig: Any = None, rig_id: str | None = None,
                rig_version: int | None = None) -> UploadInspection:
        """Inventory plus a synchronisation dry run against ``rig`` (else the log's embedded or drafted rig)."""
        from calibbev.data.mcap_frames import SyncOptions, sync
        from calibbev.data.mcap_log import McapSalvageWarning, open_log
        from calibbev.data.mcap_rig import draft_rig_from_log

        path = self.require_ready(upload_id)
        if not path.exists():
            raise NotFoundError(f"upload {upload_id}'s file was deleted")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", McapSalvageWarning)
            log_ = open_log(path, limits=self.mcap_limits())
            inv = log_.inventory()
            source = "registry"
            if rig is None:
                rig = log_.embedded_rig()
                source = "embedded"
                if rig is None:
                    rig = draft_rig_from_log(log_)
                    source = "drafted"
            report = sync(log_, rig, SyncOptions())
        return UploadInspection(upload_id=upload_id, inventory=InventoryPublic.model_validate(public_inventory(
            inv.to_dict())), rig_source=source, rig_id=rig_id, rig_version=rig_version,  # type: ignore[arg-type]
            rig_name=rig.name, sync=report.to_dict())


def _write_block(f: Any, digest: Any, block: list[bytes]) -> None:
    data = b"".join(block)
    digest.update(data)
    f.write(data)
