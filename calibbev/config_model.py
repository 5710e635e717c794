"""The one idiom for configuration in CalibBEV: a validated, typed pydantic model with a comment per field.

Every config of the library (model and training configs with their presets, the engine's ``CalibrationOptions``,
synchronisation options, decode limits, simulator configs) derives from :class:`ConfigModel`:

* construction validates (types, ranges) and raises :class:`~calibbev.errors.BadInputError` naming the fields, never
  pydantic's own ``ValidationError``, so a bad option is a 4xx in the service and a clear message in the CLI;
* unknown fields are errors (a typo in a config file or a ``--set`` key is reported, not ignored);
* :meth:`ConfigModel.replace` is a *validated* copy (pydantic's ``model_copy(update=...)`` does not validate);
* :meth:`ConfigModel.with_overrides` applies dotted keys (``{"points.num_points": 8192}``) as the command line and
  config files give them; string values are parsed as JSON where the field is not a string (``"[1, 2]"``, ``"8"``);
* :meth:`ConfigModel.to_dict` / :meth:`ConfigModel.from_dict` are the JSON form checkpoints and job rows store.
"""

from __future__ import annotations

import contextvars
import json
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

from pydantic import BaseModel, ConfigDict, ValidationError

from calibbev.errors import BadInputError

C = TypeVar("C", bound="ConfigModel")
_NESTED: contextvars.ContextVar[bool] = contextvars.ContextVar("calibbev_config_nested", default=False)


def describe_validation_error(exc: ValidationError, prefix: str = "") -> str:
    """``field.sub: message; other: message`` from a pydantic error (one entry per bad field)."""
    parts = []
    for e in exc.errors():
        loc = ".".join(str(p) for p in e.get("loc", ()))
        msg = e.get("msg", "invalid")
        if msg.startswith("Value error, "):
            msg = msg[len("Value error, "):]
        parts.append(f"{prefix}{loc}: {msg}" if loc or prefix else msg)
    return "; ".join(parts)


class ConfigModel(BaseModel):
    """Base of every configuration model (see the module docstring)."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True, validate_default=False,
                              arbitrary_types_allowed=False, protected_namespaces=())

    def __init__(self, /, **data: Any) -> None:
        if _NESTED.get():  # validating a field of an outer config: let pydantic place the error under its field
            super().__init__(**data)
            return
        token = _NESTED.set(True)
        try:
            super().__init__(**data)
        except ValidationError as exc:
            raise BadInputError(f"{type(self).__name__}: {describe_validation_error(exc)}",
                                detail={"errors": _plain_errors(exc)}) from None
        finally:
            _NESTED.reset(token)

    def __setattr__(self, name: str, value: Any) -> None:
        try:
            super().__setattr__(name, value)
        except ValidationError as exc:
            raise BadInputError(f"{type(self).__name__}: {describe_validation_error(exc)}",
                                detail={"errors": _plain_errors(exc)}) from None

    # -- copies --------------------------------------------------------------------------------------------------------

    def replace(self: C, **changes: Any) -> C:
        """A validated copy with ``changes`` (top-level fields; nested configs may be given as models or dicts)."""
        return type(self)(**{**self._shallow_fields(), **changes})

    def with_overrides(self: C, overrides: dict[str, Any]) -> C:
        """A validated copy with dotted-key overrides (``{"points.k": 8, "volume": {"size": [50, 4, 50]}}``).

        Unknown keys raise :class:`BadInputError`; a string for a non-string field is parsed as JSON first, so the
        command line's ``--set points.centroids=[256,64]`` works.
        """
        data = self.to_dict()
        for key, value in overrides.items():
            parts = key.split(".")
            target: Any = data
            model: type[BaseModel] | None = type(self)
            for part in parts[:-1]:
                sub = _sub_model(model, part)
                if sub is None or not isinstance(target.get(part), dict):
                    raise BadInputError(f"unknown config field {key!r}")
                model, target = sub, target[part]
            name = parts[-1]
            if model is None or name not in model.model_fields:
                raise BadInputError(f"unknown config field {key!r}")
            sub = _sub_model(model, name)
            if sub is not None:
                if isinstance(value, str):
                    value = _maybe_json(value)
                if not isinstance(value, dict):
                    raise BadInputError(f"{key}: expected a mapping of fields, got {value!r}")
                nested = sub.model_validate(target[name]) if isinstance(target.get(name), dict) else sub()
                target[name] = nested.with_overrides(value).to_dict() if isinstance(nested, ConfigModel) else value
                continue
            if isinstance(value, str) and value.lower() in ("none", "null") and _admits_none(model, name):
                value = None
            elif isinstance(value, str) and not _accepts_str(model, name):
                value = _maybe_json(value)
            target[name] = value
        return type(self).from_dict(data)

    # -- JSON form -----------------------------------------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able values (tuples as lists), the form checkpoints, manifests and job rows store."""
        return self.model_dump(mode="json")

    @classmethod
    def from_dict(cls: type[C], data: dict[str, Any]) -> C:
        """Rebuild from :meth:`to_dict` output (unknown keys are errors)."""
        if not isinstance(data, dict):
            raise BadInputError(f"{cls.__name__}: expected a mapping of fields, got {type(data).__name__}")
        return cls(**data)

    def _shallow_fields(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in type(self).model_fields}


def _plain_errors(exc: ValidationError) -> list[dict[str, str]]:
    return [{"field": ".".join(str(p) for p in e.get("loc", ())), "message": str(e.get("msg", ""))}
            for e in exc.errors()]


def _sub_model(model: type[BaseModel] | None, name: str) -> type[BaseModel] | None:
    if model is None or name not in model.model_fields:
        return None
    ann = model.model_fields[name].annotation
    return ann if isinstance(ann, type) and issubclass(ann, BaseModel) else None


def _accepts_str(model: type[BaseModel], name: str) -> bool:
    """Whether the field's type admits a plain string (str, a string Literal, or a union with one)."""
    return _admits_str(model.model_fields[name].annotation)


def _admits_str(ann: Any) -> bool:
    if ann is str:
        return True
    origin, args = typing.get_origin(ann), typing.get_args(ann)
    if origin is typing.Literal:
        return any(isinstance(a, str) for a in args)
    if origin is typing.Union or origin is types.UnionType:
        return any(_admits_str(a) for a in args)
    return False


def _admits_none(model: type[BaseModel], name: str) -> bool:
    ann = model.model_fields[name].annotation
    return ann is None or type(None) in typing.get_args(ann)


def _maybe_json(value: str) -> Any:
    try:
        return json.loads(value)
    except json.JSONDecodeError:
        return value


def parse_set_args(items: list[str] | None) -> dict[str, Any]:
    """``["a.b=3", "c=[1,2]"]`` -> ``{"a.b": "3", "c": "[1,2]"}`` (values are parsed by
    :meth:`ConfigModel.with_overrides`)."""
    out: dict[str, Any] = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise BadInputError(f"--set expects KEY=VALUE, got {item!r}")
        out[key.strip()] = value.strip()
    return out


def load_config_file(path: str | Path) -> dict[str, Any]:
    """A JSON or YAML file of (nested or dotted) overrides."""
    p = Path(path)
    if not p.is_file():
        raise BadInputError(f"config file not found: {p}")
    text = p.read_text()
    if p.suffix in (".yaml", ".yml"):
        import yaml

        data = yaml.safe_load(text)
    else:
        data = json.loads(text)
    if not isinstance(data, dict):
        raise BadInputError(f"{p}: expected a mapping at the top level")
    return data
