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
    """A filter for the default CNN with random weights: corrections of a few mm and
    predicted errors of 1-5 mm that depend on the history, so a missed reset or a wrong
    row shows."""
    net = FilterNet(8, uncertainty=True)
    g = torch.Generator().manual_seed(7)
    with torch.no_grad():
        for p in net.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * 0.3)
        net.unc_mlp[-1].bias.fill_(np.log(0.02 ** 2))  # about 2 mm
    meta = {"format": "softfinger-marker-filter", "version": 1, "hidden": 8, "base_model": BASE,
            "base_model_sha256": file_sha256(resolve_weights(BASE)), "mirror_average": True}  # the file says it has the head
    return MarkerFilter(net, meta).save(tmp_path_factory.mktemp("filter") / "filter.pt")


def _replay(path, infos):
    """The filter run afresh over one episode's CNN markers and pressures: (markers, predicted error) a step."""
    stream = MarkerFilter.load(path).stream(1)
    return [tuple(a[0] for a in stream.step(i["markers_cnn_mm"][None], i["pressure_kpa"][None])) for i in infos]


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
        for (want, rms), info, o in zip(_replay(filter_path, infos), infos, obs):
            np.testing.assert_allclose(info["markers_pred_mm"], want, atol=1e-9)
            np.testing.assert_allclose(o["markers"], np.clip(want.ravel() / 100.0, -1.2, 1.2), atol=1e-6)
            # the filter's predicted error replaces the CNN's (these nominal frames add no novelty)
            np.testing.assert_allclose(info["perception_uncertainty_mm"], rms, atol=1e-9)
            np.testing.assert_allclose(o["uncertainty"], rms / 100.0, atol=1e-6)
            assert np.abs(info["perception_uncertainty_cnn_mm"] - rms).max() > 0.05
            err = np.linalg.norm(want - info["markers_true_mm"], axis=1).mean()
            assert info["perception_error_mm"] == pytest.approx(err, abs=1e-9)
    # the filter moves the markers, by amounts that depend on the history
    moved = [np.abs(i["markers_pred_mm"] - i["markers_cnn_mm"]).max() for i in eps[0][0]]
    assert min(moved) > 0.05 and max(moved) - min(moved) > 0.05


def _single(path, seed, max_steps, actions_by_episode):
    """A single env's markers_pred_mm (and observations' markers), episode after episode:
    reset (seeded the first time), then that episode's actions."""
    env = gym.make("SoftFingerReach-v0", perception_filter=path, max_episode_steps=max_steps)
    out = []
    for k, acts in enumerate(actions_by_episode):
        obs, info = env.reset(seed=seed if k == 0 else None)
        ep = [(info["markers_pred_mm"], obs["markers"], obs["uncertainty"])]
        for a in acts:
            obs, _, te, tr, info = env.step(a)
            ep.append((info["markers_pred_mm"], obs["markers"], obs["uncertainty"]))
        out.append(ep)
    env.close()
    return out


# Two sub-envs whose episodes end on different steps (5 and 7), so that a reset of one
# env's history that touched the other, or a missed one, shows in the other's markers.
LENGTHS = (5, 7)


def test_gymnasium_vector_env_keeps_each_envs_history_across_autoreset(filter_path):
    from gymnasium.vector import SyncVectorEnv

    from softfinger_env.envs.perceived import PerceivedVectorEnv

    subs = SyncVectorEnv([lambda n=n: gym.make("SoftFingerReach-v0", obs_mode="image", max_episode_steps=n)
                          for n in LENGTHS])
    venv = PerceivedVectorEnv(subs, perception_filter=filter_path)
    acts = np.concatenate([ACTIONS, ACTIONS[::-1]])[:11]
    obs, info = venv.reset(seed=[4, 9])
    rows = [[(info["markers_pred_mm"][i], obs["markers"][i], obs["uncertainty"][i])] for i in range(2)]
    for a in acts:
        obs, _, te, tr, info = venv.step(np.stack([a, -a]))
        for i in range(2):
            rows[i].append((info["markers_pred_mm"][i], obs["markers"][i], obs["uncertainty"][i]))
    venv.close()
    for i, (n, seed, sign) in enumerate(zip(LENGTHS, (4, 9), (1, -1))):
        # NEXT_STEP autoreset: steps 1..n, then step n + 1 is the next episode's reset
        # frame (its action unused), then that episode's steps.
        want = _single(filter_path, seed, n, [sign * acts[:n], sign * acts[n + 1:]])
        flat = want[0] + want[1]
        assert len(flat) == len(rows[i]) == 12
        for (vm, vo, vu), (sm, so, su) in zip(rows[i], flat):
            np.testing.assert_allclose(vm, sm, atol=1e-5)
            np.testing.assert_allclose(vo, so, atol=1e-6)
            np.testing.assert_allclose(vu, su, atol=1e-6)


def test_a_partial_reset_restarts_the_masked_envs_history_and_leaves_the_others(filter_path):
    from gymnasium.vector import SyncVectorEnv

    from softfinger_env.envs.perceived import PerceivedVectorEnv

    subs = SyncVectorEnv([lambda: gym.make("SoftFingerReach-v0", obs_mode="image", max_episode_steps=50)] * 2)
    venv = PerceivedVectorEnv(subs, perception_filter=filter_path)
    with pytest.raises(ValueError, match="after a reset of every sub-env"):
        venv.reset(options={"reset_mask": np.array([True, False])})
    obs, info = venv.reset(seed=[4, 9])
    rows = [[(info["markers_pred_mm"][i], obs["markers"][i], obs["uncertainty"][i])] for i in range(2)]
    for a in ACTIONS[:3]:
        obs, _, _, _, info = venv.step(np.stack([a, -a]))
        for i in range(2):
            rows[i].append((info["markers_pred_mm"][i], obs["markers"][i], obs["uncertainty"][i]))
    before, before_unc = obs["markers"][1].copy(), obs["uncertainty"][1].copy()
    obs, info = venv.reset(seed=[11, None], options={"reset_mask": np.array([True, False])})
    # env 1 is left as it was: its last observation, not stepped, its entries masked out
    np.testing.assert_array_equal(obs["markers"][1], before)
    assert info["_markers_pred_mm"].tolist() == [True, False]
    np.testing.assert_array_equal(obs["uncertainty"][1], before_unc)
    restarted = [(info["markers_pred_mm"][0], obs["markers"][0], obs["uncertainty"][0])]
    for a in ACTIONS[3:7]:
        obs, _, _, _, info = venv.step(np.stack([a, -a]))
        restarted.append((info["markers_pred_mm"][0], obs["markers"][0], obs["uncertainty"][0]))
        rows[1].append((info["markers_pred_mm"][1], obs["markers"][1], obs["uncertainty"][1]))
    venv.close()
    (one,) = _single(filter_path, 9, 50, [-ACTIONS[:7]])  # env 1: one episode, the partial reset unseen
    (zero,) = _single(filter_path, 11, 50, [ACTIONS[3:7]])  # env 0: a new episode, a fresh history
    for got, want in ((rows[1], one), (restarted, zero)):
        assert len(got) == len(want)
        for (vm, vo, vu), (sm, so, su) in zip(got, want):
            np.testing.assert_allclose(vm, sm, atol=1e-5)
            np.testing.assert_allclose(vo, so, atol=1e-6)
            np.testing.assert_allclose(vu, su, atol=1e-6)


def test_sb3_vec_env_filters_terminal_observations_with_the_old_history_and_restarts(filter_path):
    from stable_baselines3.common.vec_env import DummyVecEnv

    from agents.vec_env import VecPerceived

    subs = DummyVecEnv([lambda n=n: gym.make("SoftFingerReach-v0", obs_mode="image", max_episode_steps=n) for n in LENGTHS])
    subs.seed(4)  # env i: seed 4 + i at the first reset
    venv = VecPerceived(subs, perception_filter=filter_path)
    acts = np.concatenate([ACTIONS, ACTIONS[::-1]])[:10]
    first = venv.reset()
    steps = []
    for a in acts:
        obs, _, dones, infos = venv.step(np.stack([a, -a]))
        steps.append((obs, dones, infos))
    venv.close()
    for i, (n, sign) in enumerate(zip(LENGTHS, (1, -1))):
        # SB3 resets an ended env inside the step: its action was the episode's last.
        (ep1, ep2) = _single(filter_path, 4 + i, n, [sign * acts[:n], sign * acts[n:]])
        np.testing.assert_allclose(first["markers"][i], ep1[0][1], atol=1e-6)
        for t, (obs, dones, infos) in enumerate(steps):
            if t + 1 < n:
                assert not dones[i]
                np.testing.assert_allclose(infos[i]["markers_pred_mm"], ep1[t + 1][0], atol=1e-5)
                np.testing.assert_allclose(obs["markers"][i], ep1[t + 1][1], atol=1e-6)
                np.testing.assert_allclose(obs["uncertainty"][i], ep1[t + 1][2], atol=1e-6)
            elif t + 1 == n:
                assert dones[i]
                np.testing.assert_allclose(infos[i]["markers_pred_mm"], ep1[n][0], atol=1e-5)
                np.testing.assert_allclose(infos[i]["terminal_observation"]["markers"], ep1[n][1], atol=1e-6)
                np.testing.assert_allclose(infos[i]["terminal_observation"]["uncertainty"], ep1[n][2], atol=1e-6)
                np.testing.assert_allclose(obs["markers"][i], ep2[0][1], atol=1e-6)  # fresh history
                np.testing.assert_allclose(obs["uncertainty"][i], ep2[0][2], atol=1e-6)
            else:
                np.testing.assert_allclose(infos[i]["markers_pred_mm"], ep2[t + 1 - n][0], atol=1e-5)
                if not dones[i]:  # (on the step that ends it, obs is the next episode's first)
                    np.testing.assert_allclose(obs["uncertainty"][i], ep2[t + 1 - n][2], atol=1e-6)


def test_a_filter_for_another_cnn_or_read_mode_is_refused(filter_path):
    with pytest.raises(FilterError, match=r"corrects 'loop-AP120k-bent' read mirror-averaged"):
        gym.make("SoftFingerReach-v0", perception_model="loop-AP120k-slim", perception_filter=filter_path)
    with pytest.raises(FilterError, match="read once"):
        make_perceived_vec("SoftFingerReach-v0", 1, vectorization_mode="sync", perception_filter=filter_path,
                           perception_mirror_average=False)
    with pytest.raises(FilterError, match="no marker filter at"):
        gym.make("SoftFingerReach-v0", perception_filter="no-such-filter")
    # its features are changes over one and two control steps: another rate is refused
    with pytest.raises(FilterError, match=r"stepped every 33 ms .* this env steps every 67 ms"):
        gym.make("SoftFingerReach-v0", perception_filter="filter-AP120k-bent", control_hz=15.0)
    with pytest.raises(FilterError, match="PerceivedVectorEnv: .*every 67 ms"):
        make_perceived_vec("SoftFingerReach-v0", 1, vectorization_mode="sync", perception_filter="filter-AP120k-bent",
                           control_hz=15.0)
    gym.make("SoftFingerReach-v0", perception_filter="filter-AP120k-bent").close()  # its own rate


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
    assert main([*args[:-4], "--epochs", "3", "--out", str(tmp_path)]) == 2  # another configuration: refused,
    assert "or --epochs 2 for the one it holds" in capsys.readouterr().err  # naming the flags of the one there
    assert MarkerFilter.load(tmp_path).has_uncertainty  # train-filter's default fits the head too
    # A folder of a filter without the head (0.27.0's, or --uncertainty-epochs 0) gets one; its markers stay.
    plain = tmp_path / "plain"
    assert main([*args[:-2], "--uncertainty-epochs", "0", "--out", str(plain)]) == 0
    before = MarkerFilter.load(plain)
    assert not before.has_uncertainty
    capsys.readouterr()
    assert main([*args[:-4], "--epochs", "3", "--out", str(plain)]) == 2  # another fit: refused, naming the flags
    err = capsys.readouterr().err  # that give it its head (the missing head is not one of them)
    assert "or --epochs 2 for the one it holds" in err and "--uncertainty-epochs" not in err
    # as a 0.26.0 folder, whose base.json did not record the episodes' rate yet
    import json

    base = plain / "episodes" / "base.json"
    held = json.loads(base.read_text())
    base.write_text(json.dumps({k: v for k, v in held.items() if k != "control_dt_s"}))
    assert main([*args[:-2], "--out", str(plain)]) == 0
    assert "now has its uncertainty head" in capsys.readouterr().out
    after = MarkerFilter.load(plain)
    assert after.has_uncertainty and after.metadata["config"]["uncertainty_epochs"] == 30
    assert json.loads(base.read_text()) == held and after.metadata["control_dt_s"] == held["control_dt_s"]
    for k, v in before.net.state_dict().items():
        assert torch.equal(v, after.net.state_dict()[k]), k
    fresh = MarkerFilter.load(tmp_path)  # the same episodes and seeds, the head fitted in one run: the same filter
    for k, v in fresh.net.state_dict().items():
        assert torch.equal(v, after.net.state_dict()[k]), k


@pytest.mark.slow
@pytest.mark.parametrize("name", ["filter-AP120k-bent", "filter-AP120k-bent-1320"])
def test_the_shipped_filters_are_for_the_default_cnn_and_lower_its_error_on_held_out_episodes(name):
    from agents.marker_filter import evaluate_filter
    from softfinger_env.envs.perceived import DEFAULT_PERCEPTION_MODEL, resolve_mirror_average

    filt = MarkerFilter.load(name)
    # A default CNN trained again needs its filter trained again (softfinger train-filter).
    filt.check_base(resolve_weights(DEFAULT_PERCEPTION_MODEL), resolve_mirror_average(DEFAULT_PERCEPTION_MODEL, None), "test")
    res = evaluate_filter(filt, n_episodes=2, seed=10_000)  # eval-perception's episodes, 2 a policy
    cnn, filtered = res["cnn"]["overall"], res["filtered"]["overall"]
    assert res["rollouts"]["frames"] == cnn["n"] == filtered["n"] > 400
    # Measured on these 6 episodes (488 frames): mean 0.550 -> 0.436 mm (0.79 of the CNN's)
    # for filter-AP120k-bent; their tip p95 is no lower (2.28 -> 2.36 mm), so only the mean
    # is held here. On 30 episodes a condition (README) the tip p95 falls too.
    assert filtered["mean_mm"] < 0.9 * cnn["mean_mm"], (cnn, filtered)
    assert filt.metadata["config"]["episodes_randomised"] >= 120 and filt.metadata["fit"]["episodes"] >= 480


@pytest.mark.parametrize("name", ["filter-AP120k-bent", "filter-AP120k-bent-1320"])
def test_the_shipped_filters_say_their_rate_and_carry_the_uncertainty_head(name):
    filt = MarkerFilter.load(name)
    assert filt.metadata["control_dt_s"] == pytest.approx(1 / 30, abs=1e-3)  # what check_rate refuses others by
    assert filt.has_uncertainty and filt.metadata["config"]["uncertainty_epochs"] == filt.metadata["uncertainty"]["epochs"]


def test_train_filters_defaults_are_the_newest_shipped_filters_recipe():
    # `softfinger train-filter --out DIR` remakes filter-AP120k-bent-1320 (its config recorded in its metadata).
    from dataclasses import asdict

    from agents.cli import build_parser
    from agents.marker_filter import FilterConfig

    meta = MarkerFilter.load("filter-AP120k-bent-1320").metadata
    assert meta["config"] == asdict(FilterConfig())
    args = build_parser().parse_args(["train-filter", "--out", "x"])
    assert (args.episodes_randomised, args.episodes_nominal, args.hidden, args.epochs, args.seed,
            args.uncertainty_epochs) == (FilterConfig.episodes_randomised, FilterConfig.episodes_nominal,
                                         FilterConfig.hidden, FilterConfig.epochs, FilterConfig.seed,
                                         FilterConfig.uncertainty_epochs)


@pytest.mark.parametrize("n_envs", [1, 2])
def test_train_agents_envs_keep_the_filter_of_their_env_kwargs(filter_path, n_envs):
    # One env goes through gym.make, several through VecPerceived: neither may drop it.
    from agents.training import make_train_env, resolve_config

    cfg = resolve_config("sac", obs_mode="perception", n_envs=n_envs, n_timesteps=10,
                         env_kwargs={"perception_filter": str(filter_path)})
    env = make_train_env(cfg)
    try:
        obs = env.reset()
        infos = env.step(np.zeros((n_envs, 4), np.float32))[3]
        assert all("markers_cnn_mm" in i for i in infos)  # present only with a filter
        assert obs["markers"].shape == (n_envs, 9)
        if n_envs > 1:  # the batched CNN in this process keeps to one thread unless the config says otherwise
            assert env.perceiver.num_threads == 1
    finally:
        env.close()


def test_perceive_batch_steps_each_history_unless_told_to_reset(filter_path):
    from softfinger_env.envs.perceived import Perceiver

    env = gym.make("SoftFingerReach-v0", obs_mode="image")
    env.reset(seed=1)
    frames = [env.step(a)[0] for a in ACTIONS[:3]]
    p = Perceiver(BASE, marker_filter=filter_path)
    p.set_max_kpa(env.unwrapped.max_kpa, "test")
    env.close()

    def batch(o):
        return {k: np.asarray(v)[None] for k, v in o.items()}

    outs = [p.perceive_batch(batch(o))[1][0] for o in frames]
    stream = MarkerFilter.load(filter_path).stream(1)
    want = [stream(r[0], r[4])[0] for r in (p.read_batch(batch(o)) for o in frames)]
    np.testing.assert_allclose(np.array(outs), np.array(want), atol=1e-9)
    np.testing.assert_allclose(p.perceive_batch(batch(frames[0]), reset=np.array([True]))[1][0], outs[0], atol=1e-9)
    with pytest.raises(ValueError, match="one history per env: it has 1, this batch has 2"):
        p.perceive_batch({k: np.concatenate([v, v]) for k, v in batch(frames[0]).items()})


def test_sb3_vec_takes_perception_keywords_given_in_env_kwargs(filter_path):
    # As gym.make takes them: inside env_kwargs they configure the wrapper (they used to be
    # dropped silently, running the default CNN unfiltered); given twice with two values, refused.
    from stable_baselines3.common.vec_env import DummyVecEnv

    from agents.vec_env import make_perceived_sb3_vec

    venv = make_perceived_sb3_vec("SoftFingerReach-v0", 1, seed=3, vec_env_cls=DummyVecEnv,
                                  env_kwargs={"perception_filter": str(filter_path), "perception_threads": 1})
    try:
        p = venv.perceiver
        assert p.marker_filter is not None and p.num_threads == 1
        venv.reset()
        assert "markers_cnn_mm" in venv.step(np.zeros((1, 4), np.float32))[3][0]
    finally:
        venv.close()
    venv = make_perceived_sb3_vec("SoftFingerReach-v0", 1, vec_env_cls=DummyVecEnv, perception_model="loop-AP120k-slim",
                                  env_kwargs={"perception_model": "loop-AP120k-slim",  # the same value twice is fine
                                              "perception_mirror_average": False})
    p = venv.perceiver
    assert p.name == "loop-AP120k-slim" and p.mirror_average is False and p.marker_filter is None
    venv.close()
    with pytest.raises(ValueError, match=r"perception_model='loop-AP120k-slim' and env_kwargs\['perception_model'\]='loop-AP'"):
        make_perceived_sb3_vec("SoftFingerReach-v0", 1, vec_env_cls=DummyVecEnv, perception_model="loop-AP120k-slim",
                               env_kwargs={"perception_model": "loop-AP"})
    # The default named explicitly is given too; a path as str or Path, or a shipped name
    # and its file, say the same.
    with pytest.raises(ValueError, match=r"perception_model='loop-AP120k-bent' and env_kwargs"):
        make_perceived_sb3_vec("SoftFingerReach-v0", 1, vec_env_cls=DummyVecEnv, perception_model=BASE,
                               env_kwargs={"perception_model": "loop-AP120k-slim"})
    from pathlib import Path

    from perception.temporal import resolve_filter

    for a, b in ((filter_path, str(filter_path)), ("filter-AP120k-bent", str(resolve_filter("filter-AP120k-bent")))):
        venv = make_perceived_sb3_vec("SoftFingerReach-v0", 1, vec_env_cls=DummyVecEnv, perception_filter=a,
                                      env_kwargs={"perception_filter": b})
        assert Path(resolve_filter(b)).samefile(resolve_filter(a)) and venv.perceiver.marker_filter is not None
        venv.close()


def test_the_env_filters_what_the_filter_was_trained_on_step_for_step():
    # train-filter reads episodes with torch (read_episode) from info's pressures; the env
    # reads with ONNX Runtime from the observation's. Along one randomised episode both
    # paths, then the filter over them, must give the same markers.
    from agents.marker_filter import filtered_with_uncertainty, read_episode_with_uncertainty
    from perception.inference import BendingPerception

    actions = np.random.default_rng(4).uniform(-1, 1, (40, 4)).astype(np.float32)
    img = gym.make("SoftFingerReach-v0", obs_mode="image", randomize=True)
    env = gym.make("SoftFingerReach-v0", perception_filter="filter-AP120k-bent", randomize=True)
    (o, i), (_, j) = img.reset(seed=21), env.reset(seed=21)
    rows, env_rows = [(o, i)], [j]
    for a in actions:
        rows.append(img.step(a)[::4])
        env_rows.append(env.step(a)[4])
    img.close()
    env.close()
    episode = {"images": np.stack([o["image"] for o, _ in rows]),
               "pressure_kpa": np.array([i["pressure_kpa"] for _, i in rows], dtype=np.float64),
               "markers_mm": np.array([i["markers_true_mm"] for _, i in rows])}
    model = BendingPerception.load(BASE)
    ep, cnn_unc, nov = read_episode_with_uncertainty(model, episode, mirror_average=True)
    np.testing.assert_allclose(ep.cnn_markers_mm, [j["markers_cnn_mm"] for j in env_rows], atol=1e-4)  # measured 1.5e-5
    np.testing.assert_allclose(cnn_unc, [j["perception_uncertainty_cnn_mm"] for j in env_rows], atol=1e-4)
    ((offline, rms),) = filtered_with_uncertainty(MarkerFilter.load("filter-AP120k-bent"), [ep])
    online = np.array([j["markers_pred_mm"] for j in env_rows])
    np.testing.assert_allclose(online, offline, atol=1e-4)
    assert np.abs(online - ep.cnn_markers_mm).max() > 0.1  # the filter did correct them
    # the shipped filter's own error estimate, with what the frames' novelty adds, is the env's
    np.testing.assert_allclose([j["perception_uncertainty_mm"] for j in env_rows], rms + model.novelty_excess_mm(nov),
                               atol=1e-3)
    assert np.abs(rms - cnn_unc).mean() > 0.1


@pytest.mark.slow
def test_eval_perception_measures_a_filter_in_the_same_pass_as_the_models(tmp_path, filter_path):
    # One pass of the episodes feeds the per-frame models and the filter: its figures are
    # evaluate_filter's, which renders the episodes on its own, and its CNN-alone figures
    # are the model's own entry, on the same frames.
    import json

    from agents.cli import main
    from agents.marker_filter import evaluate_filter

    assert main(["eval-perception", "--rollouts", "--episodes", "1", "--seed", "10000", "--weights", BASE,
                 "--mirror-average", "--filter", str(filter_path), "--out", str(tmp_path / "e")]) == 0
    got = json.loads((tmp_path / "e" / "eval_perception.json").read_text())
    entry = got[f"{BASE}, mirror-averaged, filtered by {filter_path.parent.name}"]  # a filter.pt goes by its folder
    want = evaluate_filter(MarkerFilter.load(filter_path), n_episodes=1, seed=10_000)
    for part in ("overall", "per_policy", "per_lighting", "heatmap", "uncertainty", "cnn_uncertainty"):
        assert entry[part] == json.loads(json.dumps(want["filtered"][part]))  # the same episodes, the same numbers
    # the filter's head (random here) says nothing like the CNN's own of the filtered markers
    assert entry["uncertainty"]["actual_over_predicted_rms"] != pytest.approx(
        entry["cnn_uncertainty"]["actual_over_predicted_rms"], rel=0.05)

    def flat(d, pre=""):
        return {k: v for key, val in d.items() for k, v in (flat(val, f"{pre}{key}/").items() if isinstance(val, dict)
                                                             else [(pre + key, val)])}

    # The per-frame path reads its frames in other batches: float rounding apart.
    assert flat(entry["cnn_alone"]) == pytest.approx(flat(got[f"{BASE}, mirror-averaged"]["overall"]), rel=1e-5)
    assert entry["rollouts"]["frames"] == want["rollouts"]["frames"] == got[BASE]["rollouts"]["frames"]
    assert entry["overall"]["mean_mm"] != pytest.approx(entry["cnn_alone"]["mean_mm"], rel=1e-3)  # the filter acts


def test_the_filters_uncertainty_is_its_predicted_error_plus_what_the_frames_novelty_adds(filter_path, tmp_path):
    from softfinger_env.envs.perceived import Perceiver

    p = Perceiver(BASE, marker_filter=filter_path)
    markers, pressure = np.full((3, 3, 3), 10.0), np.full((3, 4), 20.0)
    cnn_unc = np.full((3, 3), 0.7)
    out, ok, unc = p.filter_step(markers, pressure, np.full((3, 4), 0.25), np.ones(3, bool), cnn_unc,
                                 np.array([0.5, 1.0, 2.5]))
    want_m, rms = MarkerFilter.load(filter_path).stream(3).step(markers, pressure)
    spread_mm = p.model.net.marker_spread.double().numpy() * p.model.marker_scale_mm
    assert spread_mm.min() > 1.0  # the default CNN's markers spread over its training frames
    np.testing.assert_allclose(out, want_m, atol=1e-12)
    np.testing.assert_allclose(unc, rms + np.array([0.0, 0.0, 1.5])[:, None] * spread_mm, atol=1e-9)
    with pytest.raises(ValueError, match="pass novelty"):  # leaving it out would drop what novelty adds
        p.filter_step(markers, pressure, np.full((3, 4), 0.25), np.ones(3, bool), cnn_unc)
    # a filter without the head gives the CNN's uncertainty as it came
    plain = MarkerFilter.load(filter_path)
    plain = MarkerFilter(FilterNet(8), {k: v for k, v in plain.metadata.items() if k != "uncertainty"}).save(tmp_path / "f.pt")
    p_plain = Perceiver(BASE, marker_filter=plain)
    assert p_plain.filter_step(markers, pressure, np.full((3, 4), 0.25), np.ones(3, bool), cnn_unc,
                               np.array([0.5, 1.0, 2.5]))[2] is cnn_unc


def test_train_filter_fits_on_its_fixed_thread_count_and_restores_the_setting(tmp_path, monkeypatch):
    # The fit's result depends on torch's thread count: train-filter fixes it, so the
    # same command remakes the same filter on any machine of this kind.
    import json

    import agents.marker_filter as mf

    seen = []

    def collect(out, cfg, progress):
        (tmp_path / "episodes").mkdir(exist_ok=True)
        (tmp_path / "episodes" / "base.json").write_text(json.dumps({"base_model": BASE}))
        return []

    def fit(*args, **kwargs):
        seen.append(torch.get_num_threads())
        raise RuntimeError("stop here")

    def head(*args, **kwargs):
        seen.append(torch.get_num_threads())
        raise RuntimeError("stop at the head")

    monkeypatch.setattr(mf, "collect_episodes", collect)
    monkeypatch.setattr(mf, "fit_filter", fit)
    monkeypatch.setattr(mf, "fit_uncertainty", head)
    assert mf.FIT_THREADS == 2  # what the shipped filters were fitted on
    before = torch.get_num_threads()
    other = 1 if mf.FIT_THREADS != 1 else 2
    torch.set_num_threads(other)
    try:
        with pytest.raises(RuntimeError, match="stop here"):
            mf.train_filter(tmp_path)
        assert seen == [mf.FIT_THREADS] and torch.get_num_threads() == other
        # the head, fitted after the markers' network: on the same threads too
        monkeypatch.setattr(mf, "fit_filter", lambda *a, **k: (seen.append(torch.get_num_threads()), _filter_for_head())[1])
        with pytest.raises(RuntimeError, match="stop at the head"):
            mf.train_filter(tmp_path)
        assert seen == [mf.FIT_THREADS] * 3 and torch.get_num_threads() == other
    finally:
        torch.set_num_threads(before)


def _filter_for_head():
    return MarkerFilter(FilterNet(4), {"base_model": BASE, "base_model_sha256": "0" * 64, "mirror_average": True})
