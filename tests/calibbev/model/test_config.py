"""Model configs (calibbev.model.config): presets as validated ConfigModels, dotted overrides, the JSON form."""

from __future__ import annotations

import json

import pytest

from calibbev.errors import BadInputError
from calibbev.model.config import PRESETS, ModelConfig, PointEncoderConfig, get_config


@pytest.mark.parametrize("name", list(PRESETS))
def test_presets_round_trip_through_the_json_form(name):
    cfg = get_config(name)
    d = cfg.to_dict()
    assert d["image_size"] == list(cfg.image_size) and isinstance(d["points"]["centroids"], list)  # JSON: lists
    again = ModelConfig.from_dict(json.loads(json.dumps(d)))
    assert again == cfg and again == PRESETS[name]
    assert again.image_size == cfg.image_size and isinstance(again.points.centroids, tuple)  # tuples come back


def test_get_config_is_a_fresh_validated_copy():
    cfg = get_config("paper", {"points.k": "8", "points.centroids": "[256, 64]", "bev.translation_scale": 2})
    assert (cfg.points.k, cfg.points.centroids, cfg.bev.translation_scale) == (8, (256, 64), 2.0)
    assert cfg.points.num_points == PRESETS["paper"].points.num_points  # the other fields keep the preset's value
    cfg.points.k = 4  # assignment is validated, and leaves the shared preset alone
    plain = get_config("paper")
    assert plain.points.k == 16 and plain is not PRESETS["paper"] and plain.points is not PRESETS["paper"].points
    with pytest.raises(BadInputError, match=r"points\.k"):
        get_config("lite", {"points.k": "many"})
    with pytest.raises(BadInputError, match=r"volume\.size"):
        get_config("lite", {"volume.size": "[1, 2]"})  # three values needed
    with pytest.raises(BadInputError, match=r"unknown config field 'points\.nope'"):
        get_config("lite", {"points.nope": 1})
    with pytest.raises(BadInputError, match="unknown model preset"):
        get_config("huge")
    with pytest.raises(BadInputError, match="channels"):
        cfg.channels = "wide"
    assert cfg.channels == PRESETS["paper"].channels  # a refused assignment changes nothing
    with pytest.raises(BadInputError, match="nope"):
        PointEncoderConfig(nope=3)
    with pytest.raises(BadInputError):
        ModelConfig.from_dict({**ModelConfig().to_dict(), "extra": 1})
