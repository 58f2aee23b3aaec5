"""The recipes of the shipped models (agents/recipes.py) are what the shipped weights were made with."""

from __future__ import annotations

import json

import pytest

from agents.cli import main
from agents.recipes import DATASETS, RECIPES, dataset_configs, reproduce
from perception.inference import SHIPPED, WEIGHTS_DIR
from perception.train import _with_defaults
from softfinger_env.datagen.collect import CollectConfig


def _json(d):
    return json.loads(json.dumps(d))  # tuples as lists, as stored


def test_every_shipped_model_has_a_recipe_and_every_recipe_a_dataset():
    assert set(RECIPES) == set(SHIPPED)
    assert {d for r in RECIPES.values() for d in r.datasets} == set(DATASETS)


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_weights_were_made_by_their_recipe(name):
    meta = json.loads((WEIGHTS_DIR / f"{name}.json").read_text())
    recipe = RECIPES[name]
    train = _json(recipe.train_config().to_dict())
    # Keys added after a model was made hold their defaults there (what the older code did).
    stored = _with_defaults({"train_config": meta["train_config"]})["train_config"]
    # Threads change the speed, not the recipe.
    train.pop("num_threads")
    stored.pop("num_threads")
    assert stored == train
    stored_parts = meta["dataset_collect_config"]
    if len(recipe.datasets) == 1:
        stored_parts = [stored_parts]
    assert len(stored_parts) == len(recipe.datasets)
    defaults = _json(CollectConfig().to_dict())
    for ds_name, stored_collect in zip(recipe.datasets, stored_parts):
        collect, _ = dataset_configs(ds_name)
        assert {**defaults, **stored_collect} == _json(collect.to_dict()), ds_name


def test_unknown_models_are_refused(tmp_path, capsys):
    with pytest.raises(ValueError, match=r"models must be among \['default-A', 'default-B', 'loop-A', 'loop-A2', 'loop-AP', 'loop-AP48k', 'loop-AP72k', 'loop-AP120k-bent', 'loop-AP120k-slim', 'every-level-A'\], got \['loop-C'\]"):
        reproduce(tmp_path, ["loop-C"])
    with pytest.raises(SystemExit):
        main(["reproduce-weights", "--out", str(tmp_path), "--models", "loop-C"])
    assert "invalid choice: 'loop-C'" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []
