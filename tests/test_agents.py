"""SB3 agents: training on every observation mode, resumable runs, the held-out
evaluation, the perception backbone as a features extractor, the shipped rl-zoo3
YAML, and the Ray sweep."""

from __future__ import annotations

import json
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch

import softfinger_env  # noqa: F401
from agents.evaluation import run_episodes, summarize
from agents.training import ALGOS, OBS_MODES, algo_kwargs, load_agent, load_hyperparams, resolve_config, train_agent

TINY = {"learning_starts": 32, "batch_size": 16, "buffer_size": 2000, "policy_kwargs": "dict(net_arch=[16])"}
TINY_PPO = {"n_steps": 32, "batch_size": 16, "n_epochs": 1, "n_envs": 1, "policy_kwargs": "dict(net_arch=[16])"}


def _tiny(algo: str) -> dict:
    return dict(TINY_PPO if algo == "ppo" else TINY)


@pytest.mark.slow
@pytest.mark.parametrize("obs_mode", OBS_MODES)
@pytest.mark.parametrize("algo", ALGOS)
def test_each_algorithm_learns_on_each_observation_mode(algo, obs_mode):
    from stable_baselines3.common.env_util import make_vec_env

    from agents.training import _algo_class

    hp = {**load_hyperparams(algo, "SoftFingerReach-v0"), **_tiny(algo)}
    kw = algo_kwargs(algo, hp)
    policy = hp["policy"]
    env = make_vec_env("SoftFingerReach-v0", n_envs=1, seed=0, env_kwargs={"obs_mode": obs_mode})
    model = _algo_class(algo)(policy, env, seed=0, device="cpu", **kw)
    before = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(64)
    assert model.num_timesteps == 64
    changed = sum(not torch.equal(a, b) for a, b in zip(before, model.policy.parameters()))
    assert changed > 0, "no parameter moved: nothing was learnt"
    obs = env.reset()
    action, _ = model.predict(obs, deterministic=True)
    assert action.shape == (1, 4) and np.all(np.abs(action) <= 1.0)
    env.close()


def test_the_shipped_yaml_is_rl_zoo3s_format_with_a_dict_policy():
    for algo in ALGOS:
        for env_id in ("SoftFingerReach-v0", "SoftFingerTrack-v0"):
            hp = load_hyperparams(algo, env_id)
            assert hp["policy"] == "MultiInputPolicy"  # the observation is a Dict
            assert hp["n_timesteps"] > 0
            kw = algo_kwargs(algo, hp)
            assert isinstance(kw["policy_kwargs"], dict) and kw["policy_kwargs"]["net_arch"]
    td3 = algo_kwargs("td3", load_hyperparams("td3", "SoftFingerReach-v0"))
    assert td3["action_noise"]._sigma.tolist() == [0.1] * 4
    with pytest.raises(ValueError, match="no entry for 'Nope-v0'"):
        load_hyperparams("sac", "Nope-v0")
    with pytest.raises(ValueError, match="algo must be one of"):
        resolve_config("a2c")
    with pytest.raises(ValueError, match="obs_mode must be one of"):
        resolve_config("sac", obs_mode="pixels")
    cfg = resolve_config("sac", obs_mode="state", overrides={"gamma": 0.5}, env_kwargs={"tip_payload_g": 5.0})
    assert cfg["hyperparams"]["gamma"] == 0.5
    assert cfg["env_kwargs"] == {"obs_mode": "state", "randomize": False, "tip_payload_g": 5.0}


@pytest.mark.slow
def test_rl_zoo3_trains_from_the_shipped_yaml(tmp_path):
    pytest.importorskip("rl_zoo3")
    from agents.training import hyperparams_file

    cmd = [sys.executable, "-m", "rl_zoo3.train", "--gym-packages", "softfinger_env", "--env", "SoftFingerReach-v0",
           "--algo", "sac", "--conf-file", str(hyperparams_file("sac")), "-n", "150", "--eval-freq", "-1",
           "--env-kwargs", "obs_mode:'state'", "-params", "learning_starts:50", "-f", str(tmp_path), "--seed", "0"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert list(tmp_path.glob("sac/SoftFingerReach-v0_1/SoftFingerReach-v0.zip"))


RUN = {"obs_mode": "state", "n_timesteps": 300, "eval_freq": 150, "eval_episodes": 2, "checkpoint_freq": 100,
       "overrides": {**TINY, "learning_starts": 50}}


@pytest.mark.slow
def test_a_run_saves_evaluates_resumes_and_says_when_it_is_finished(tmp_path):
    out = tmp_path / "run"
    said: list[str] = []
    rows: list[dict] = []
    train_agent(out, "sac", progress_bar=False, say=said.append, on_eval=rows.append, **RUN)
    meta = json.loads((out / "model.json").read_text())
    assert meta["timesteps"] == 300 and meta["algo"] == "sac"
    csv_steps = [float(line.split(",")[0]) for line in (out / "eval.csv").read_text().splitlines()[1:]]
    assert csv_steps == [150.0, 300.0]
    # on_eval saw each evaluation; the last is the final model's (after the last gradient step).
    assert rows[-1]["timesteps"] == 300 and rows[-1]["marker_error_median_mm"] == meta["final_eval"]["marker_error_median_mm"]
    assert (out / "best_model.zip").is_file() and load_agent(out / "best_model.zip").softfinger["algo"] == "sac"
    # Only the newest checkpoint is kept, with its replay buffer.
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == [
        "rl_model_300_steps.zip", "rl_model_replay_buffer_300_steps.npz"]
    # The saved model is the one evaluated: reloaded, it measures the same on the same seeds.
    model = load_agent(out)
    again = summarize(run_episodes(model, "SoftFingerReach-v0", model.softfinger["env_kwargs"],
                                   seeds=range(*meta["eval_seeds"]), env_wrapper=model.softfinger["env_wrapper"]))
    assert again["marker_error_median_mm"] == pytest.approx(meta["final_eval"]["marker_error_median_mm"], abs=1e-9)
    # A finished run started again says so and changes nothing.
    stamp = (out / "model.zip").stat().st_mtime_ns
    said.clear()
    train_agent(out, "sac", progress_bar=False, say=said.append, **RUN)
    assert "already finished" in said[0] and (out / "model.zip").stat().st_mtime_ns == stamp
    # Another configuration in the same folder is refused, naming what differs.
    with pytest.raises(ValueError, match="different run.*n_timesteps"):
        train_agent(out, "sac", progress_bar=False, say=said.append, **{**RUN, "n_timesteps": 400})


class _Opens:
    """A pickle that creates a file as it is read: a stand-in for any call."""

    def __init__(self, path) -> None:
        self.path = str(path)

    def __reduce__(self):
        return open, (self.path, "w")


class _Interrupt:
    """on_eval that stops the process (as Ctrl-C would) at the `nth` evaluation of step `at`."""

    def __init__(self, at: int, nth: int = 1) -> None:
        self.at, self.left = at, nth

    def __call__(self, row: dict) -> None:
        if row["timesteps"] == self.at:
            self.left -= 1
            if self.left == 0:
                raise KeyboardInterrupt


@pytest.mark.slow
def test_an_interrupted_run_resumes_from_its_checkpoint_with_its_replay_buffer(tmp_path):
    out = tmp_path / "run"
    said: list[str] = []
    # Stopped at the evaluation of step 150: the newest checkpoint is step 100's.
    with pytest.raises(KeyboardInterrupt):
        train_agent(out, "sac", progress_bar=False, say=said.append, on_eval=_Interrupt(150), **RUN)
    assert not (out / "model.json").exists()
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == [
        "rl_model_100_steps.zip", "rl_model_replay_buffer_100_steps.npz"]
    # Stopped again in the final evaluation (the second of step 300), after the last checkpoint.
    said.clear()
    with pytest.raises(KeyboardInterrupt):
        train_agent(out, "sac", progress_bar=False, say=said.append, on_eval=_Interrupt(300, nth=2), **RUN)
    assert not (out / "model.json").exists()
    assert any("resuming from rl_model_100_steps.zip" in s for s in said)
    assert any("replay buffer of 100 transitions restored" in s for s in said), said
    # The third start has nothing left to train: it evaluates and finishes.
    said.clear()
    train_agent(out, "sac", progress_bar=False, say=said.append, **RUN)
    assert any("resuming from rl_model_300_steps.zip" in s for s in said)
    meta = json.loads((out / "model.json").read_text())
    assert meta["timesteps"] == 300
    lines = (out / "eval.csv").read_text().splitlines()[1:]
    assert [float(line.split(",")[0]) for line in lines] == [150.0, 300.0]
    wall = [float(line.split(",")[1]) for line in lines]
    assert wall[1] > wall[0] > 0  # the training clock carries over the resumes


def test_a_replay_buffer_is_kept_as_arrays_and_restored_row_for_row(tmp_path):
    from stable_baselines3.common.buffers import DictReplayBuffer

    from agents.policy_files import PolicyFileError, load_replay_buffer, save_replay_buffer

    env = gym.make("SoftFingerReach-v0", obs_mode="state")
    rng = np.random.default_rng(0)

    def buffer(size=8):
        return DictReplayBuffer(size, env.observation_space, env.action_space, device="cpu")

    for steps in (5, 11):  # part-filled, then wrapped round (full, position 3)
        buf = buffer()
        obs = {k: np.asarray(v)[None] for k, v in env.observation_space.sample().items()}
        for _ in range(steps):
            nxt = {k: v + rng.normal(size=v.shape).astype(v.dtype) for k, v in obs.items()}
            buf.add(obs, nxt, rng.uniform(-1, 1, (1, 4)).astype(np.float32), rng.normal(size=1), np.array([False]),
                    [{"TimeLimit.truncated": False}])
            obs = nxt
        path = save_replay_buffer(buf, tmp_path / f"b{steps}.npz")
        again = buffer()
        assert load_replay_buffer(again, path) == min(steps, 8)
        assert (again.pos, again.full) == (buf.pos, buf.full) == (steps % 8, steps >= 8)
        for part in ("observations", "next_observations"):
            for k in buf.observations:
                np.testing.assert_array_equal(getattr(again, part)[k], getattr(buf, part)[k])
        for k in ("actions", "rewards", "dones", "timeouts"):
            np.testing.assert_array_equal(getattr(again, k), getattr(buf, k))
    # Nothing pickled is read, and a buffer of other spaces or size is refused by name.
    z = dict(np.load(path))
    np.savez(tmp_path / "obj.npz", **{**z, "actions": np.array([object()] * 8, dtype=object)})
    with pytest.raises(PolicyFileError, match="obj.npz: 'actions' is object"):  # refused on its header, never read
        load_replay_buffer(buffer(), tmp_path / "obj.npz")
    np.savez(tmp_path / "shape.npz", **{**z, "actions": z["actions"][:, :, :2]})
    with pytest.raises(PolicyFileError, match="'actions' is float32 \\(8, 1, 2\\), expected float32 \\(8, 1, 4\\)"):
        load_replay_buffer(buffer(), tmp_path / "shape.npz")
    with pytest.raises(PolicyFileError, match="buffer of 8 rows \\(optimize_memory_usage=False\\), the resumed model's holds 16"):
        load_replay_buffer(buffer(16), path)
    np.savez(tmp_path / "nan.npz", **{**z, "rewards": np.full_like(z["rewards"], np.nan)})
    with pytest.raises(PolicyFileError, match="'rewards' holds non-finite"):
        load_replay_buffer(buffer(), tmp_path / "nan.npz")
    (tmp_path / "cut.npz").write_bytes(path.read_bytes()[:100])
    with pytest.raises(PolicyFileError, match="cut.npz: not a readable"):
        load_replay_buffer(buffer(), tmp_path / "cut.npz")
    # Members are checked on the zip's directory and their headers before any is read.
    np.savez(tmp_path / "names.npz", **{k: v for k, v in z.items() if k != "dones"}, junk=np.zeros(3))
    with pytest.raises(PolicyFileError, match="missing \\['dones'\\], unexpected \\['junk'\\]"):
        load_replay_buffer(buffer(), tmp_path / "names.npz")
    np.savez(tmp_path / "big.npz", **{**z, "actions": np.zeros((1000, 1, 4), np.float32)})
    with pytest.raises(PolicyFileError, match="'actions' takes 16128 bytes, more than the 4224"):
        load_replay_buffer(buffer(), tmp_path / "big.npz")
    full_at_end = {**z, "full": np.bool_(False), "pos": np.int64(8)}
    np.savez(tmp_path / "pos.npz", **full_at_end)
    with pytest.raises(PolicyFileError, match="position 8 is outside its 8 rows"):
        load_replay_buffer(buffer(), tmp_path / "pos.npz")
    for bad in ({"pos": np.array([3, 4])}, {"full": np.str_("yes")}, {"pos": np.float64(3.7)}):
        np.savez(tmp_path / "meta.npz", **{**z, **bad})
        with pytest.raises(PolicyFileError, match=f"'{next(iter(bad))}' must be a single"):
            load_replay_buffer(buffer(), tmp_path / "meta.npz")


def test_a_memory_saving_replay_buffer_keeps_the_last_next_observation():
    """SB3's ReplayBuffer with optimize_memory_usage keeps each transition's next
    observation in the following row of `observations`: the row after the last one
    written is kept too, so the newest transition samples as it was stored."""
    import tempfile
    from pathlib import Path

    from stable_baselines3.common.buffers import ReplayBuffer

    from agents.policy_files import load_replay_buffer, save_replay_buffer

    space, act = gym.spaces.Box(-10, 10, (3,), np.float32), gym.spaces.Box(-1, 1, (2,), np.float32)

    def buffer():
        return ReplayBuffer(6, space, act, device="cpu", optimize_memory_usage=True, handle_timeout_termination=False)

    for steps in (4, 9):
        buf = buffer()
        for t in range(steps):
            buf.add(np.full((1, 3), t, np.float32), np.full((1, 3), t + 1, np.float32), np.zeros((1, 2), np.float32),
                    np.array([float(t)]), np.array([False]), [{}])
        with tempfile.TemporaryDirectory() as d:
            again = buffer()
            load_replay_buffer(again, save_replay_buffer(buf, Path(d) / "b.npz"))
        np.testing.assert_array_equal(again.observations, buf.observations)
        newest = (buf.pos - 1) % 6
        assert again.observations[(newest + 1) % 6, 0, 0] == steps  # the newest transition's next observation


@pytest.mark.slow
def test_a_checkpoint_with_a_pickled_buffer_resumes_only_when_trusted(tmp_path):
    """A run interrupted under 0.15.0 (SB3's pickled buffer beside its checkpoint) is
    not unpickled unless its owner says so; then it resumes from it."""
    from stable_baselines3 import SAC
    from stable_baselines3.common.buffers import DictReplayBuffer

    from agents.policy_files import PolicyFileError, load_replay_buffer

    out = tmp_path / "run"
    with pytest.raises(KeyboardInterrupt):
        train_agent(out, "sac", progress_bar=False, say=lambda s: None, on_eval=_Interrupt(150), **RUN)
    folder = out / "checkpoints"
    # A checkpoint whose saved observation space opens a file as it is unpickled is
    # refused as load_agent refuses it, and nothing from it runs.
    import pickle
    import shutil

    from agents.policy_files import rewrite_model_file

    ckpt = folder / "rl_model_100_steps.zip"
    shutil.copy(ckpt, tmp_path / "kept.zip")
    rewrite_model_file(tmp_path / "kept.zip", ckpt, pickled={"observation_space": pickle.dumps(_Opens(tmp_path / "ran"))})
    with pytest.raises(PolicyFileError, match="rl_model_100_steps.zip.*observation_space"):
        train_agent(out, "sac", progress_bar=False, say=lambda s: None, **RUN)
    assert not (tmp_path / "ran").exists()
    shutil.copy(tmp_path / "kept.zip", ckpt)
    # What 0.15.0 left: the same transitions, pickled by SB3.
    model = SAC.load(folder / "rl_model_100_steps.zip")  # this test's own file
    model.replay_buffer = DictReplayBuffer(model.buffer_size, model.observation_space, model.action_space, device="cpu")
    load_replay_buffer(model.replay_buffer, folder / "rl_model_replay_buffer_100_steps.npz")
    model.save_replay_buffer(folder / "rl_model_replay_buffer_100_steps.pkl")
    (folder / "rl_model_replay_buffer_100_steps.npz").unlink()
    with pytest.raises(PolicyFileError, match="rl_model_replay_buffer_100_steps.pkl.*pickle.*--trust-code"):
        train_agent(out, "sac", progress_bar=False, say=lambda s: None, **RUN)
    said: list[str] = []
    train_agent(out, "sac", progress_bar=False, say=said.append, trust_code=True, **RUN)
    assert any("replay buffer of 100 transitions restored" in s for s in said), said
    assert json.loads((out / "model.json").read_text())["timesteps"] == 300


def test_a_wall_clock_budget_stops_training(tmp_path):
    said: list[str] = []
    train_agent(tmp_path / "r", "sac", progress_bar=False, say=said.append,
                **{**RUN, "n_timesteps": 100_000, "max_wall_s": 2.0, "eval_freq": 10_000})
    meta = json.loads((tmp_path / "r" / "model.json").read_text())
    n = meta["timesteps"]
    assert RUN["overrides"]["learning_starts"] < n < 100_000, n  # it made gradient updates
    assert any("wall-clock budget" in s for s in said)
    # stop_at_steps=N retrains the budget-stopped run exactly; n_timesteps=N alone makes
    # one more transition and update, so it does not.
    budget = {**RUN, "n_timesteps": 100_000, "eval_freq": 10_000}
    train_agent(tmp_path / "again", "sac", progress_bar=False, say=lambda s: None, **budget, stop_at_steps=n)
    train_agent(tmp_path / "plain", "sac", progress_bar=False, say=lambda s: None, **{**budget, "n_timesteps": n})
    weights = {k: load_agent(tmp_path / k).policy.state_dict() for k in ("r", "again", "plain")}
    assert json.loads((tmp_path / "again" / "run.json").read_text())["stop_at_steps"] == n
    assert all(torch.equal(weights["r"][k], weights["again"][k]) for k in weights["r"])
    assert not all(torch.equal(weights["r"][k], weights["plain"][k]) for k in weights["r"])
    with pytest.raises(ValueError, match="stop_at_steps"):
        train_agent(tmp_path / "bad", "sac", progress_bar=False, say=lambda s: None, **{**RUN, "stop_at_steps": 301})


def test_the_perception_backbone_gives_the_policy_what_the_sensor_reads():
    from stable_baselines3 import SAC

    from agents.features import PerceptionExtractor
    from softfinger_env.envs.perceived import Perceiver

    env = gym.make("SoftFingerReach-v0", obs_mode="image")
    obs, _ = env.reset(seed=3)
    for _ in range(15):
        obs, *_ = env.step(np.array([1.0, -1.0, -1.0, 0.5], np.float32))
    for freeze in (True, False):
        model = SAC("MultiInputPolicy", env, batch_size=8, learning_starts=8, buffer_size=100, seed=0, device="cpu",
                    policy_kwargs={"features_extractor_class": PerceptionExtractor,
                                   "features_extractor_kwargs": {"freeze": freeze}})
        t = model.policy.obs_to_tensor(obs)[0]
        f = model.actor.extract_features(t, model.actor.features_extractor).detach().numpy()[0]
        markers, probs, _, _ = Perceiver("loop-A")(obs["image"][None])
        np.testing.assert_allclose(f[:9], markers.reshape(-1) / 100.0, atol=1e-5)
        np.testing.assert_allclose(f[9:13], probs[0], atol=1e-6)
        np.testing.assert_allclose(f[13:], np.concatenate([obs["pressure"], obs["target"]]), atol=1e-7)
        net = model.actor.features_extractor.net
        before = [p.detach().clone() for p in net.parameters()]
        model.learn(24)
        moved = any(not torch.equal(a, b) for a, b in zip(before, net.parameters()))
        assert moved == (not freeze), f"freeze={freeze}: the backbone {'moved' if moved else 'stayed'}"
    with pytest.raises(ValueError, match="reads obs\\['image'\\]"):
        PerceptionExtractor(gym.make("SoftFingerReach-v0", obs_mode="state").observation_space)
    env.close()


def test_the_backbone_reads_the_default_model_mirror_averaged_as_the_perceived_observation_does():
    from agents.features import PerceptionExtractor
    from softfinger_env.envs.perceived import DEFAULT_PERCEPTION_MODEL, Perceiver

    env = gym.make("SoftFingerReach-v0", obs_mode="image")
    obs, _ = env.reset(seed=5)
    for _ in range(12):  # a bend up-right, off the mirror planes, so that each view differs
        obs, *_ = env.step(np.array([0.6, -1.0, -1.0, 0.2], np.float32))
    kpa = env.unwrapped.max_kpa
    batch = {k: torch.as_tensor(np.asarray(v)[None]) for k, v in obs.items()}
    batch["image"] = batch["image"].permute(0, 3, 1, 2).float() / 255.0  # what SB3 hands an extractor
    space = gym.spaces.Dict({**env.observation_space.spaces, "image": gym.spaces.Box(0, 255, (3, 115, 224), np.uint8)})
    read = {}
    for mirror in (None, True, False):
        ext = PerceptionExtractor(space, perception_model=DEFAULT_PERCEPTION_MODEL, max_kpa=kpa, mirror_average=mirror)
        assert ext.mirror_average == (mirror is not False)  # the default model's own setting: on
        with torch.no_grad():
            read[mirror] = f = ext(batch).numpy()[0]
        perceiver = Perceiver(DEFAULT_PERCEPTION_MODEL, mirror_average=mirror is not False)
        perceiver.set_max_kpa(kpa, "test")
        markers, probs, _, _ = perceiver(obs["image"][None], np.asarray(obs["pressure"])[None] * kpa)
        np.testing.assert_allclose(f[:9], markers.reshape(-1) / 100.0, atol=2e-5)
        np.testing.assert_allclose(f[9:13], probs[0], atol=2e-6)
    assert np.abs(read[True][:9] - read[False][:9]).max() > 1e-4  # the views differ: averaging them is a change
    with pytest.raises(ValueError, match="mirror_average must be True, False or None"):
        PerceptionExtractor(space, perception_model=DEFAULT_PERCEPTION_MODEL, max_kpa=kpa, mirror_average="yes")
    env.close()


@pytest.mark.slow
def test_the_ray_sweep_runs_two_trials_locally_and_skips_them_when_done(tmp_path):
    pytest.importorskip("ray")
    from agents.sweep import plot_sweep, sweep, trials

    base = {**RUN, "n_timesteps": 120, "eval_freq": 60, "overrides": {**TINY, "learning_starts": 30}}
    results = sweep(tmp_path / "sw", grid={"gamma": [0.5, 0.9]}, seeds=[0], base=base, max_concurrent=2)
    assert sorted(r["name"] for r in results) == ["gamma=0.5_seed=0", "gamma=0.9_seed=0"]
    for r in results:
        run = json.loads((tmp_path / "sw" / "runs" / r["name"] / "run.json").read_text())
        assert run["hyperparams"]["gamma"] == r["point"]["gamma"]
        assert [e["timesteps"] for e in r["evals"]] == [60.0, 120.0]
    assert plot_sweep(results, tmp_path / "sw" / "p.png").stat().st_size > 1000
    # Started again, nothing is trained: every trial's run is finished and left as it was.
    stamps = {r["name"]: (tmp_path / "sw" / "runs" / r["name"] / "model.zip").stat().st_mtime_ns for r in results}
    assert [r["final_eval"] for r in sweep(tmp_path / "sw", grid={"gamma": [0.5, 0.9]}, seeds=[0], base=base)] == \
        [r["final_eval"] for r in results]
    assert stamps == {n: (tmp_path / "sw" / "runs" / n / "model.zip").stat().st_mtime_ns for n in stamps}
    with pytest.raises(ValueError, match="gamma"):
        trials({"gamma": "0.9"}, [0])
    with pytest.raises(ValueError, match="'learning_rat' is not a SAC keyword"):
        trials({"learning_rat": [1e-3]}, [0])  # a typo fails before any trial starts


@pytest.mark.slow
def test_perceived_vector_envs_train_through_one_batched_cnn(tmp_path):
    from agents.training import make_train_env
    from agents.vec_env import VecPerceived

    cfg = resolve_config("sac", obs_mode="perception", n_envs=2, n_timesteps=80, eval_freq=80, eval_episodes=1,
                         overrides={**TINY, "learning_starts": 20})
    env = make_train_env(cfg)
    assert isinstance(env, VecPerceived) and env.num_envs == 2
    env.close()
    train_agent(tmp_path / "r", "sac", progress_bar=False, say=lambda s: None, **{
        k: cfg[k] for k in ("n_timesteps", "n_envs", "eval_freq", "eval_episodes")}, obs_mode="perception",
        overrides={**TINY, "learning_starts": 20})
    meta = json.loads((tmp_path / "r" / "model.json").read_text())
    assert meta["timesteps"] == 80 and "perception_error_mean_mm" in meta["final_eval"]


def test_a_run_folders_logs_are_read_or_refused_by_name(tmp_path):
    from agents.training import EVAL_CSV_FIELDS, _read_eval_csv, _read_progress

    p = tmp_path / "progress.json"
    p.write_text(json.dumps({"wall_s": 12.5, "timesteps": 300}))
    assert _read_progress(p) == (12.5, 300)
    for bad in ({"wall_s": float("inf"), "timesteps": 3}, {"wall_s": 1.0}, {"wall_s": "x", "timesteps": 3},
                {"wall_s": 1.0, "timesteps": 2.5}, {"wall_s": -1.0, "timesteps": 3}):
        p.write_text(json.dumps(bad))
        with pytest.raises(ValueError, match="progress.json"):
            _read_progress(p)
    p.write_text("{not json")
    with pytest.raises(ValueError, match="progress.json must hold"):
        _read_progress(p)
    c = tmp_path / "eval.csv"
    header = ",".join(EVAL_CSV_FIELDS)
    c.write_text(header + "\n" + ",".join(["100", "2.5"] + ["0.5"] * (len(EVAL_CSV_FIELDS) - 2)) + "\n")
    assert _read_eval_csv(c)[0]["timesteps"] == 100.0 and _read_eval_csv(c)[0]["wall_s"] == 2.5
    for row in (["100", "inf"] + ["0.5"] * (len(EVAL_CSV_FIELDS) - 2), ["100", "x"], ["100"]):
        c.write_text(header + "\n" + ",".join(row) + "\n")
        with pytest.raises(ValueError, match="eval.csv must be train-agent's evaluation log"):
            _read_eval_csv(c)


def test_a_run_folder_whose_checkpoints_lead_elsewhere_is_refused(tmp_path):
    """A sent run folder with checkpoints/ (or tb/) linked to a folder elsewhere would have
    the run write there and delete the old checkpoints it finds; a checkpoint file that
    is a link could be read without bound."""
    from agents.training import _check_run_folder

    victim = tmp_path / "victim"
    victim.mkdir()
    (victim / "rl_model_5_steps.zip").write_bytes(b"precious")
    for part in ("checkpoints", "tb"):
        run = tmp_path / f"run-{part}"
        run.mkdir()
        (run / part).symlink_to(victim, target_is_directory=True)
        with pytest.raises(ValueError, match=f"run-{part}/{part} is a link or lies outside the run folder"):
            _check_run_folder(run)
        with pytest.raises(ValueError, match="is a link or lies outside"):
            train_agent(run, "sac", progress_bar=False, say=lambda s: None, **RUN)
    run = tmp_path / "run-file"
    (run / "checkpoints").mkdir(parents=True)
    (run / "checkpoints" / "rl_model_100_steps.zip").symlink_to("/dev/zero")
    with pytest.raises(ValueError, match="rl_model_100_steps.zip is a link or not a plain file"):
        _check_run_folder(run)
    assert (victim / "rl_model_5_steps.zip").read_bytes() == b"precious"
    _check_run_folder(tmp_path / "fresh")  # a folder not made yet is fine
