"""The shared config base: validation errors in the library's hierarchy, validated copies, dotted overrides."""

from __future__ import annotations

import pytest
from pydantic import Field

from calibbev.config_model import ConfigModel, load_config_file, parse_set_args
from calibbev.errors import BadInputError


class Inner(ConfigModel):
    k: int = Field(16, ge=1)  # neighbours
    widths: tuple[int, ...] = (32, 64)
    name: str | None = None


class Outer(ConfigModel):
    preset: str = "lite"
    scale: float = 1.0
    mode: str = "a"
    flag: bool = False
    inner: Inner = Field(default_factory=Inner)


def test_bad_values_raise_bad_input_naming_the_field():
    with pytest.raises(BadInputError, match=r"inner\.k"):
        Outer(inner={"k": 0})
    with pytest.raises(BadInputError, match=r"unknown|extra|nope"):
        Outer(nope=1)
    o = Outer()
    with pytest.raises(BadInputError, match="scale"):
        o.scale = "not a number"
    assert o.scale == 1.0  # a refused assignment leaves the old value


def test_replace_is_validated_and_leaves_the_original():
    o = Outer()
    p = o.replace(scale=2.0)
    assert (o.scale, p.scale) == (1.0, 2.0)
    with pytest.raises(BadInputError):
        o.replace(inner={"k": -1})


def test_dotted_overrides_parse_strings_as_json_where_the_field_is_not_a_string():
    o = Outer().with_overrides({"inner.k": "8", "inner.widths": "[1, 2, 3]", "scale": "0.5", "preset": "[x]",
                                "flag": "true", "inner.name": "null"})
    assert o.inner.k == 8 and o.inner.widths == (1, 2, 3) and o.scale == 0.5 and o.flag is True
    assert o.preset == "[x]"  # a string field keeps the text as given
    assert o.inner.name is None
    nested = Outer().with_overrides({"inner": {"k": 4}})
    assert nested.inner.k == 4 and nested.inner.widths == (32, 64)
    for bad in ({"inner.nope": 1}, {"nope": 1}, {"scale.x": 1}, {"inner": 3}):
        with pytest.raises(BadInputError):
            Outer().with_overrides(bad)
    with pytest.raises(BadInputError, match="k"):
        Outer().with_overrides({"inner.k": "many"})


def test_dict_round_trip():
    o = Outer(scale=3.0, inner=Inner(k=2, widths=(5,)))
    d = o.to_dict()
    assert d["inner"]["widths"] == [5]  # JSON form
    assert Outer.from_dict(d) == o
    with pytest.raises(BadInputError):
        Outer.from_dict({**d, "extra": 1})
    with pytest.raises(BadInputError):
        Outer.from_dict([1, 2])  # type: ignore[arg-type]


def test_set_args_and_config_files(tmp_path):
    assert parse_set_args(["a.b=3", "c = [1,2]"]) == {"a.b": "3", "c": "[1,2]"}
    with pytest.raises(BadInputError):
        parse_set_args(["novalue"])
    (tmp_path / "c.yaml").write_text("inner:\n  k: 3\n")
    assert Outer().with_overrides(load_config_file(tmp_path / "c.yaml")).inner.k == 3
    (tmp_path / "l.json").write_text("[1]")
    with pytest.raises(BadInputError, match="mapping"):
        load_config_file(tmp_path / "l.json")
    with pytest.raises(BadInputError, match="not found"):
        load_config_file(tmp_path / "missing.json")
