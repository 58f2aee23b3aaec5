"""The shipped SAC policy: loads by name, is what its recipe says, and reaches."""

from __future__ import annotations

import pytest

from agents.evaluation import run_episodes, summarize
from agents.recipes import AGENT_RECIPES
from agents.training import POLICIES_DIR, load_agent


def test_every_recipe_is_shipped_with_the_metadata_it_describes():
    for name, recipe in AGENT_RECIPES.items():
        assert "sac" in name
        model = load_agent(name)
        meta = model.softfinger
        assert (POLICIES_DIR / (name.replace("-", "_") + ".zip")).stat().st_size < 5_000_000  # small
        assert meta["algo"] == recipe["algo"] and meta["env_id"] == recipe["env_id"]
        assert meta["timesteps"] == recipe["n_timesteps"] and meta["seed"] == recipe["seed"]
        assert meta["env_kwargs"]["obs_mode"] == recipe["obs_mode"]
        for k, v in recipe["env_kwargs"].items():
            assert meta["env_kwargs"][k] == v


@pytest.mark.slow
def test_the_shipped_sac_reaches_on_fresh_seeds_through_the_sensor():
    model = load_agent("sac-reach-perception")
    kw = {k: v for k, v in model.softfinger["env_kwargs"].items()}
    # Seeds no training or benchmark uses; a reduced form of its target (95 %, median <= 1 mm on 100).
    s = summarize(run_episodes(model, "SoftFingerReach-v0", kw, seeds=range(300_000, 300_010),
                               env_wrapper=model.softfinger.get("env_wrapper")))
    assert s["success_rate"] >= 0.8 and s["marker_error_median_mm"] <= 1.5, s
    assert s["perception_error_mean_mm"] > 0  # it saw the CNN's markers, not the truth
