"""The marker filter in the loop: one env, the Gymnasium and SB3 vector paths (each
env's history, restarted at its resets), refusals, and train-filter's resume."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

import softfinger_env  # noqa: F401
from perception.inference import resolve_weights
from perception.temporal import FilterError, FilterNet, MarkerFilter, file_sha256
from softfinger_env.envs.perceived import make_perceived_vec

BASE = "loop-AP120k-bent"
ACTIONS = np.random.default_rng(1).uniform(-1, 1, (12, 4)).astype(np.float32)


@pytest.fixture(scope="module")
def filter_path(tmp_path_factory):
    """A filter for the default CNN with random weights: corrections of a few mm that
    depend on the history, so a missed reset or a wrong row shows."""
    net = FilterNet(8)
    g = torch.Generator().manual_seed(7)
    with torch.no_grad():
        for p in net.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * 0.3)
    meta = {"format": "softfinger-marker-filter", "version": 1, "hidden": 8, "base_model": BASE,
            "base_model_sha256": file_sha256(resolve_weights(BASE)), "mirror_average": True}
    return MarkerFilter(net, meta).save(tmp_path_factory.mktemp("filter") / "filter.pt")


def _replay(path, infos):
    """The filter run afresh over one episode's CNN markers and pressures."""
    stream = MarkerFilter.load(path).stream(1)
    return [stream(i["markers_cnn_mm"][None], i["pressure_kpa"][None])[0] for i in infos]


def _episodes(path, seed, n_steps, max_steps):
    """Infos of a single env's episodes back to back (reset again when one ends), in order."""
    env = gym.make("SoftFingerReach-v0", perception_filter=path, max_episode_steps=max_steps)
    eps, (obs, info) = [], env.reset(seed=seed)
    cur, obs_cur = [info], [obs]
    for a in ACTIONS[:n_steps]:
        obs, _, te, tr, info = env.step(a)
        cur.append(info)
        obs_cur.append(obs)
        if te or tr:
            eps.append((cur, obs_cur))
            obs, info = env.reset()
            cur, obs_cur = [info], [obs]
    eps.append((cur, obs_cur))
    env.close()
    return eps


def test_one_env_filters_the_cnns_markers_over_its_episode_and_restarts_at_reset(filter_path):
    eps = _episodes(filter_path, seed=4, n_steps=9, max_steps=5)
    assert [len(e[0]) for e in eps] == [6, 5]  # reset + 5 steps, then reset + 4 steps
    for infos, obs in eps:
        for want, info, o in zip(_replay(filter_path, infos), infos, obs):
            np.testing.assert_allclose(info["markers_pred_mm"], want, atol=1e-9)
            np.testing.assert_allclose(o["markers"], np.clip(want.ravel() / 100.0, -1.2, 1.2), atol=1e-6)
            err = np.linalg.norm(want - info["markers_true_mm"], axis=1).mean()
            assert info["perception_error_mm"] == pytest.approx(err, abs=1e-9)
    # the filter moves the markers, by amounts that depend on the history
    moved = [np.abs(i["markers_pred_mm"] - i["markers_cnn_mm"]).max() for i in eps[0][0]]
    assert min(moved) > 0.05 and max(moved) - min(moved) > 0.05


def test_gymnasium_vector_env_keeps_each_envs_history_across_autoreset(filter_path):
    venv = make_perceived_vec("SoftFingerReach-v0", num_envs=2, vectorization_mode="sync", perception_filter=filter_path,
                              max_episode_steps=5)
    obs, info = venv.reset(seed=[4, 9])
    rows = [info["markers_pred_mm"][0]]
    for a in ACTIONS[:10]:
        obs, _, te, tr, info = venv.step(np.stack([a, -a]))
        rows.append(info["markers_pred_mm"][0])
        np.testing.assert_allclose(obs["markers"][0], np.clip(rows[-1].ravel() / 100.0, -1.2, 1.2), atol=1e-6)
    venv.close()
    # NEXT_STEP autoreset: steps 1-5, then step 6 is the next episode's reset frame
    single = _episodes(filter_path, seed=4, n_steps=9, max_steps=5)
    want = [i["markers_pred_mm"] for i in single[0][0]] + [i["markers_pred_mm"] for i in single[1][0]]
    # after the reset frame the vector env consumed one action for the reset: steps shift by one
    np.testing.assert_allclose(np.array(rows[:7]), np.array(want[:7]), atol=1e-5)


def test_sb3_vec_env_filters_terminal_observations_with_the_old_history_and_restarts(filter_path):
    from stable_baselines3.common.vec_env import DummyVecEnv

    from agents.vec_env import make_perceived_sb3_vec

    venv = make_perceived_sb3_vec("SoftFingerReach-v0", n_envs=2, seed=4, vec_env_cls=DummyVecEnv,
                                  perception_filter=filter_path, env_kwargs={"max_episode_steps": 5})
    first = venv.reset()
    infos_all = []
    for a in ACTIONS[:7]:
        obs, _, dones, infos = venv.step(np.stack([a, -a]))
        infos_all.append((obs, dones, infos))
    venv.close()
    # make_vec_env seeds env i with seed + i; SB3 resets an ended env inside the step
    single = _episodes(filter_path, seed=4, n_steps=7, max_steps=5)
    (ep1, ep1_obs), (ep2, ep2_obs) = single
    np.testing.assert_allclose(first["markers"][0], ep1_obs[0]["markers"], atol=1e-5)
    for t in range(4):
        np.testing.assert_allclose(infos_all[t][2][0]["markers_pred_mm"], ep1[t + 1]["markers_pred_mm"], atol=1e-5)
    obs5, dones5, infos5 = infos_all[4]
    assert dones5[0]
    np.testing.assert_allclose(infos5[0]["markers_pred_mm"], ep1[5]["markers_pred_mm"], atol=1e-5)
    np.testing.assert_allclose(infos5[0]["terminal_observation"]["markers"], ep1_obs[5]["markers"], atol=1e-5)
    np.testing.assert_allclose(obs5["markers"][0], ep2_obs[0]["markers"], atol=1e-5)  # the new episode, fresh history
    np.testing.assert_allclose(infos_all[5][2][0]["markers_pred_mm"], ep2[1]["markers_pred_mm"], atol=1e-5)


def test_a_filter_for_another_cnn_or_read_mode_is_refused(filter_path):
    with pytest.raises(FilterError, match=r"corrects 'loop-AP120k-bent' read mirror-averaged"):
        gym.make("SoftFingerReach-v0", perception_model="loop-AP120k-slim", perception_filter=filter_path)
    with pytest.raises(FilterError, match="read once"):
        make_perceived_vec("SoftFingerReach-v0", 1, vectorization_mode="sync", perception_filter=filter_path,
                           perception_mirror_average=False)
    with pytest.raises(FilterError, match="no marker filter at"):
        gym.make("SoftFingerReach-v0", perception_filter="no-such-filter")


@pytest.mark.slow
def test_train_filter_resumes_an_interrupted_collection_and_says_when_done(tmp_path, capsys):
    from agents.cli import main

    args = ["train-filter", "--episodes-randomised", "0", "--episodes-nominal", "1", "--epochs", "2", "--out", str(tmp_path)]
    assert main(args) == 0
    first = (tmp_path / "filter.pt").read_bytes()
    eps = sorted((tmp_path / "episodes").glob("*.npz"))
    assert len(eps) == 3
    # interrupted after one episode was lost and before the fit: only that one is collected again
    stamps = {p.name: p.stat().st_mtime_ns for p in eps}
    eps[1].unlink()
    (tmp_path / "filter.pt").unlink()
    assert main(args) == 0
    assert {p.name: p.stat().st_mtime_ns for p in eps if p != eps[1]} == {k: v for k, v in stamps.items() if k != eps[1].name}
    assert eps[1].exists() and (tmp_path / "filter.pt").read_bytes() == first  # the same episodes and seed: the same filter
    capsys.readouterr()
    assert main(args) == 0
    assert "already trained; nothing to do" in capsys.readouterr().out
    assert main([*args[:-4], "--epochs", "3", "--out", str(tmp_path)]) == 2  # another configuration: refused


@pytest.mark.slow
def test_the_shipped_filter_is_for_the_default_cnn_and_lowers_its_error_on_held_out_episodes():
    from agents.marker_filter import evaluate_filter
    from softfinger_env.envs.perceived import DEFAULT_PERCEPTION_MODEL, resolve_mirror_average

    filt = MarkerFilter.load("filter-AP120k-bent")
    # A default CNN trained again needs its filter trained again (softfinger train-filter).
    filt.check_base(resolve_weights(DEFAULT_PERCEPTION_MODEL), resolve_mirror_average(DEFAULT_PERCEPTION_MODEL, None), "test")
    res = evaluate_filter(filt, n_episodes=2, seed=10_000)  # eval-perception's episodes, 2 a policy
    cnn, filtered = res["cnn"]["overall"], res["filtered"]["overall"]
    assert res["rollouts"]["frames"] == cnn["n"] == filtered["n"] > 400
    # Measured on these 6 episodes (488 frames): mean 0.550 -> 0.436 mm (0.79 of the CNN's);
    # their tip p95 is no lower (2.28 -> 2.36 mm), so only the mean is held here. On 30
    # episodes a condition (README) the tip p95 falls too.
    assert filtered["mean_mm"] < 0.9 * cnn["mean_mm"], (cnn, filtered)
