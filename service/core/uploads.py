"""MCAP uploads: streamed to disk with a size limit and SHA-256, verified, addressed by generated id only.

The body is written to ``<data_dir>/tmp/<id>.part`` as it arrives (never held in memory); chunks are gathered into
1 MiB blocks and written and hashed in a worker thread, so the event loop never blocks on the disk. Once complete the
whole file is verified (:func:`service.core.mcap_verify.verify_mcap`: every record, chunk CRCs, the summary against
the data, nothing after the closing magic) and its inventory read (:func:`calibbev.data.mcap_log.open_log`): a
damaged, truncated or padded log, or one with no messages, is refused with a 4xx naming the problem and deleted. Only
then is it moved to ``<data_dir>/uploads/<id>.mcap`` and marked ``ready``.

**Ownership.** An upload being received belongs to the API process receiving it (``owner``, the process's instance
id ``api-<host>-<pid>-<random>``), which renews ``heartbeat_at`` of all its uploads every
``upload_heartbeat_seconds``. :meth:`UploadStore.sweep_stale` (at start-up and from the maintenance thread) removes
only the uploads of dead owners: a heartbeat older than ``upload_stale_seconds``, or an owner on this host whose
process is gone; the uploads other live processes are receiving on the same data dir are left alone.
"""

from __future__ import annotations

import hashlib
import logging
import os
import re
import shutil
import time
import warnings
from collections.abc import AsyncIterator
from datetime import datetime, timedelta
from pathlib import Path
from typing import Any

import anyio
from anyio import to_thread
from sqlalchemy import or_, select, update

from calibbev.errors import BadInputError, ConflictError, CorruptFileError, InsufficientDataError, NotFoundError
from service.db.database import Database
from service.db.models import JobRow, UploadRow
from service.db.pagination import keyset_page
from service.db.types import utcnow
from service.errors import InsufficientStorageError, PayloadTooLargeError
from service.ids import is_id, new_id, new_instance_id, owner_is_dead_here
from service.schemas.uploads import InventoryPublic, UploadInspection, UploadList, UploadPublic
from service.settings import Settings

log = logging.getLogger("calibbev.service.uploads")

BLOCK = 1 << 20
ROOM_CHECK_BYTES = 64 << 20  # free space is checked again every this many bytes received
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


def free_bytes(path: Path) -> int:
    """Free space of the file system holding ``path``, for this process."""
    return shutil.disk_usage(path).free


def _to_public(row: UploadRow) -> UploadPublic:
    inv = InventoryPublic.model_validate(row.inventory) if row.inventory else None
    return UploadPublic(id=row.id, filename=row.filename, content_type=row.content_type, size_bytes=row.size_bytes,
                        sha256=row.sha256, status=row.status, created_at=row.created_at,  # type: ignore[arg-type]
                        inventory=inv)


class UploadStore:
    def __init__(self, db: Database, settings: Settings, owner: str | None = None) -> None:
        self.db = db
        self.settings = settings
        self.owner = owner or new_instance_id()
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

    def check_room(self, more_bytes: int) -> None:
        """507 when writing ``more_bytes`` would leave less than ``min_free_bytes`` on the data dir's disk."""
        floor = self.settings.min_free_bytes
        free = free_bytes(self.settings.data_dir)
        if free - more_bytes < floor:
            need = f" for {more_bytes} more bytes" if more_bytes else ""
            raise InsufficientStorageError(
                f"the server has no room{need}: {free} bytes free on its data disk, and it keeps at least {floor} "
                "free (CALIBBEV_MIN_FREE_BYTES); nothing was stored", detail={"free_bytes": free,
                                                                              "min_free_bytes": floor})

    async def receive(self, chunks: AsyncIterator[bytes], *, content_type: str, filename: str | None,
                      expected_sha256: str | None, created_by: str | None,
                      on_bytes: Any = None, declared_bytes: int | None = None) -> UploadPublic:
        """Stream ``chunks`` to disk, verify, and register the upload. Raises 413 over the limit, 422 for a
        checksum mismatch or a file that is not a whole, undamaged MCAP log, 507 when the disk is full or would go
        below the free-space floor (the file and the row are deleted in every failure)."""
        if expected_sha256 is not None and not _SHA256_RE.match(expected_sha256):
            raise BadInputError("X-Content-SHA256 must be 64 hex digits")
        upload_id = new_id("upl")
        limit = self.settings.max_upload_bytes
        part = self.tmp / f"{upload_id}.part"
        if declared_bytes is not None:
            await to_thread.run_sync(self.check_room, declared_bytes)
        now = utcnow()
        row = UploadRow(id=upload_id, filename=clean_filename(filename), content_type=content_type, size_bytes=0,
                        status="receiving", created_at=now, created_by=created_by, owner=self.owner,
                        heartbeat_at=now)
        await to_thread.run_sync(self._insert, row)
        digest = hashlib.sha256()
        size = 0
        try:
            f = await to_thread.run_sync(lambda: open(part, "wb"))
            try:
                block: list[bytes] = []
                pending = 0
                next_room_check = ROOM_CHECK_BYTES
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
                        if size >= next_room_check:  # keep the free-space floor for the database and the jobs
                            await to_thread.run_sync(self.check_room, 0)
                            next_room_check = size + ROOM_CHECK_BYTES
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
            if row is None:  # swept meanwhile: this process looked dead to another (a stalled heartbeat)
                self.path(upload_id).unlink(missing_ok=True)
                raise ConflictError(f"upload {upload_id} was removed while it was being received (its receiving "
                                    "process looked gone to another); send it again")
            row.size_bytes, row.sha256, row.status, row.inventory = size, sha, "ready", inventory
        return self.get(upload_id)

    def _validate(self, path: Path) -> dict[str, Any]:
        from calibbev.data.mcap_log import McapSalvageWarning, open_log
        from service.core.mcap_verify import verify_mcap

        t0 = time.perf_counter()
        verify_mcap(path, self.mcap_limits().max_record_bytes)
        log.debug("verified %s in %.2f s", path.name, time.perf_counter() - t0)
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

    def heartbeat(self, now: datetime | None = None) -> int:
        """Renew this process's uploads in progress (a write: ``/readyz`` uses it as its write probe)."""
        with self.db.write() as s:
            return s.execute(update(UploadRow).where(UploadRow.owner == self.owner,
                                                     UploadRow.status == "receiving")
                             .values(heartbeat_at=now or utcnow())).rowcount

    def sweep_stale(self, now: datetime | None = None) -> int:
        """Remove the uploads in progress of dead owners, and their partial files: a heartbeat older than
        ``upload_stale_seconds`` (or none), or an owner on this host whose process is gone. Partial files without
        a row are removed once they are as old as a stale heartbeat. Returns the number of rows removed."""
        now = now or utcnow()
        cutoff = now - timedelta(seconds=self.settings.upload_stale_seconds)
        with self.db.read() as s:
            rows = list(s.execute(select(UploadRow.id, UploadRow.owner, UploadRow.heartbeat_at, UploadRow.created_at)
                                  .where(UploadRow.status == "receiving", UploadRow.owner.is_distinct_from(self.owner)
                                         | UploadRow.heartbeat_at.is_(None))))
        stale = [r.id for r in rows if (r.heartbeat_at or r.created_at) < cutoff or owner_is_dead_here(r.owner)]
        removed = 0
        if stale:
            with self.db.write() as s:
                for upload_id in stale:
                    # conditional: an owner that renewed in the meantime keeps its upload
                    n = s.execute(UploadRow.__table__.delete().where(
                        UploadRow.id == upload_id, UploadRow.status == "receiving",
                        or_(UploadRow.heartbeat_at.is_(None), UploadRow.heartbeat_at < cutoff,
                            UploadRow.owner.in_([r.owner for r in rows if r.id == upload_id
                                                 and owner_is_dead_here(r.owner)] or [""])))).rowcount
                    removed += n
            for upload_id in stale:
                if not self._has_row(upload_id):
                    (self.tmp / f"{upload_id}.part").unlink(missing_ok=True)
        age = self.settings.upload_stale_seconds
        for p in self.tmp.glob("*.part"):
            try:
                if time.time() - p.stat().st_mtime > age and not self._has_row(p.stem):
                    p.unlink(missing_ok=True)
            except FileNotFoundError:
                continue
        if removed:
            log.warning("removed %d uploads in progress whose receiving process is gone", removed)
        return removed

    def _has_row(self, upload_id: str) -> bool:
        with self.db.read() as s:
            return s.get(UploadRow, upload_id) is not None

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
