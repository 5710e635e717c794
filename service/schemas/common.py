"""Models shared by every resource: the problem document and pagination."""

from __future__ import annotations

from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field

#: Integers that reach the database are bounded to what every backend stores (32-bit versions, 64-bit stamps).
Version = Annotated[int, Field(ge=1, le=2**31 - 1)]
class Problem(BaseModel):
    """An RFC 9457 problem document (``application/problem+json``)."""

    model_config = ConfigDict(extra="allow")

    type: str = Field(description="URI naming the kind of problem", examples=["https://calibbev.dev/problems/not-found"])
    title: str
    status: int
    detail: str
    instance: str | None = Field(None, description="the request path")
    code: str = Field(description="stable machine-readable slug, e.g. 'invalid-rig'")
    errors: list[dict[str, Any]] | None = Field(None, description="one entry per invalid field (validation errors)")


class StrictModel(BaseModel):
    model_config = ConfigDict(extra="forbid")


PROBLEM_RESPONSES: dict[int | str, dict[str, Any]] = {
    status: {"model": Problem, "description": text, "content": {"application/problem+json": {}}}
    for status, text in (
        (400, "bad request"),
        (401, "missing or unknown API key"),
        (403, "the API key lacks the scope"),
        (404, "no such resource"),
        (409, "conflicts with the resource's state"),
        (413, "over a size limit"),
        (415, "unsupported media type or format"),
        (422, "invalid input"),
        (500, "internal error"),
    )
}
