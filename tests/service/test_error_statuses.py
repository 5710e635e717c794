"""HTTP statuses belong to the service: library errors carry codes only; service.errors maps classes to statuses."""

from __future__ import annotations

import inspect

import pytest

import calibbev.errors as lib
import service.errors as svc
from calibbev.errors import CalibBEVError
from service.errors import STATUSES, TITLES, error_to_dict, status_of


def defined_in(module) -> list[type[CalibBEVError]]:
    return [c for _, c in inspect.getmembers(module, inspect.isclass)
            if issubclass(c, CalibBEVError) and c.__module__ == module.__name__]


LIB = defined_in(lib)
SVC = defined_in(svc)

#: Every class's status, as the API has always answered.
EXPECTED = {
    "CalibBEVError": 500, "BadInputError": 422, "ShapeError": 422, "RigValidationError": 422, "CorruptFileError": 422,
    "MessageDecodeError": 422,
    "UnsupportedFormatError": 415, "LimitExceededError": 413, "InsufficientDataError": 422, "NotFoundError": 404,
    "ConfigMismatchError": 409, "ConflictError": 409, "CancelledError": 409,
    "UnauthorizedError": 401, "ForbiddenError": 403, "UnsupportedMediaTypeError": 415, "PayloadTooLargeError": 413,
    "IdempotencyKeyReusedError": 422, "ServiceUnavailableError": 503,
    # infrastructure faults and transport limits (issue 16)
    "DatabaseUnavailableError": 503, "StorageUnavailableError": 503, "InsufficientStorageError": 507,
    "RequestTimeoutError": 408, "UriTooLongError": 414, "HeaderTooLargeError": 431,
}


def test_the_modules_define_the_classes_this_test_knows():
    # A new class must get a status decided here (and in STATUSES if it should differ from its parent's).
    assert sorted(c.__name__ for c in LIB + SVC) == sorted(EXPECTED)


@pytest.mark.parametrize("cls", LIB + SVC, ids=lambda c: c.__name__)
def test_every_error_class_has_a_status_from_the_table_and_a_title(cls: type[CalibBEVError]):
    status = status_of(cls)
    assert status == EXPECTED[cls.__name__]
    assert status == next(STATUSES[k] for k in cls.__mro__ if k in STATUSES)  # the table, walked by MRO
    assert status_of(cls("boom")) == status  # an instance answers like its class
    assert cls.code in TITLES, f"{cls.__name__}.code {cls.code!r} has no title in service.errors.TITLES"
    body = error_to_dict(cls("boom"))
    assert (body["status"], body["code"], body["title"]) == (status, cls.code, TITLES[cls.code])


@pytest.mark.parametrize("cls", LIB + SVC, ids=lambda c: c.__name__)
def test_no_error_class_carries_an_http_status(cls: type[CalibBEVError]):
    assert not hasattr(cls, "status"), f"{cls.__name__} has a 'status': statuses live in service.errors.STATUSES"
    assert not hasattr(cls("boom"), "status")


def test_the_table_keys_are_error_classes_with_http_statuses():
    assert all(isinstance(k, type) and issubclass(k, CalibBEVError) for k in STATUSES)
    assert all(isinstance(v, int) and 400 <= v <= 599 for v in STATUSES.values())
    assert STATUSES[CalibBEVError] == 500


def test_a_subclass_outside_the_table_gets_its_nearest_ancestors_status():
    class Odd(lib.ShapeError):
        code = "odd"

    class Odder(Odd, lib.NotFoundError):  # MRO: Odd, ShapeError, BadInputError, ..., NotFoundError
        pass

    class Plain(CalibBEVError):
        pass

    assert (status_of(Odd), status_of(Odder), status_of(Plain)) == (422, 422, 500)
    from calibbev.data.mcap_decode import MessageDecodeError  # a library error outside calibbev.errors

    assert status_of(MessageDecodeError("bad message")) == 422


def test_unauthorized_answers_with_www_authenticate():
    import asyncio

    from starlette.requests import Request

    request = Request({"type": "http", "method": "GET", "path": "/v1/rigs", "headers": [], "query_string": b""})
    response = asyncio.run(svc._calibbev_handler(request, svc.UnauthorizedError("no API key")))
    assert response.status_code == 401 and "www-authenticate" in response.headers
    response = asyncio.run(svc._calibbev_handler(request, svc.ForbiddenError("no scope")))
    assert response.status_code == 403 and "www-authenticate" not in response.headers
    response = asyncio.run(svc._calibbev_handler(request, lib.ShapeError("wrong shape")))
    assert response.status_code == 422
