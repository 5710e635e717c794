"""Keyset pagination over a time-ordered id column: the one implementation behind every list endpoint.

A page is ``limit`` rows in ``id`` order (``asc``: oldest first; ``desc``: newest first). The next page starts after
the last id seen, so rows created while a client pages never shift the pages (an ``OFFSET`` would). One row more than
``limit`` is fetched to know whether there is a next page; the last page has no cursor.

The cursor is :func:`service.ids.encode_cursor` of ``{"after": id}`` (ascending) or ``{"before": id}`` (descending).
A cursor that does not decode, or lacks the key of the list's direction (e.g. an ascending list's cursor passed to a
descending list), is a :class:`~calibbev.errors.BadInputError` (422 ``bad-input``).
"""

from __future__ import annotations

from typing import Any, Literal

from sqlalchemy import Select
from sqlalchemy.orm import InstrumentedAttribute, Session

from calibbev.errors import BadInputError
from service.ids import BAD_CURSOR, decode_cursor, encode_cursor

Direction = Literal["asc", "desc"]

#: The cursor member that holds the last id seen, per direction.
CURSOR_KEYS: dict[str, str] = {"asc": "after", "desc": "before"}


def keyset_page(session: Session, query: Select[Any], id_column: InstrumentedAttribute[str], *,
                direction: Direction, limit: int, cursor: str | None,
                id_prefix: str | None = None) -> tuple[list[Any], str | None]:
    """Run one page of ``query`` in ``session``: ``(rows, next_cursor)``.

    ``query`` selects ORM entities with any filters of the caller already applied, and no ``ORDER BY`` or ``LIMIT``
    (this function adds the keyset condition, the order by ``id_column`` and the limit). ``id_column`` is the entity's
    unique, string id attribute (e.g. ``JobRow.id``). An empty or absent ``cursor`` is the first page.
    ``next_cursor`` is None on the last page. With ``id_prefix`` (generated ids such as ``job_...``), a cursor whose
    id has another prefix (another list's cursor) is refused too.
    """
    if direction not in CURSOR_KEYS:
        raise ValueError(f"direction must be 'asc' or 'desc', not {direction!r}")
    key = CURSOR_KEYS[direction]
    ascending = direction == "asc"
    if cursor:
        last = decode_cursor(cursor).get(key)
        if not isinstance(last, str) or (id_prefix is not None and not last.startswith(id_prefix + "_")):
            raise BadInputError(BAD_CURSOR)
        query = query.where(id_column > last if ascending else id_column < last)
    query = query.order_by(id_column if ascending else id_column.desc()).limit(limit + 1)
    rows = list(session.scalars(query))
    more = len(rows) > limit
    rows = rows[:limit]
    next_cursor = encode_cursor({key: getattr(rows[-1], id_column.key)}) if more and rows else None
    return rows, next_cursor
