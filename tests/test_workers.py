"""GroupedAsyncVectorEnv: several sub-envs a worker process, Gymnasium's semantics."""

from __future__ import annotations

import functools
import os
import signal
import time

import gymnasium as gym
import numpy as np
import pytest

import softfinger_env  # noqa: F401  (registers the ids)
from softfinger_env.envs.perceived import make_perceived_vec
from softfinger_env.envs.workers import GroupedAsyncVectorEnv, check_num_workers

# Episodes of 7 steps: the 15 steps below end two of them a sub-env, the second on the last step.
make_image = functools.partial(gym.make, "SoftFingerReach-v0", obs_mode="image", max_episode_steps=7)


_RL_ZOO_KEYS = ("TimeLimit.truncated", "_TimeLimit.truncated")


def _assert_same(a, b, where):
    for k in a[0]:
        np.testing.assert_array_equal(a[0][k], b[0][k], err_msg=f"{where}: obs {k}")
        assert a[0][k].dtype == b[0][k].dtype, (where, k)
    for name, x, y in zip(("reward", "terminated", "truncated"), a[1:4], b[1:4]):
        np.testing.assert_array_equal(x, y, err_msg=f"{where}: {name}")
        assert x.dtype == y.dtype, (where, name)
    # rl_zoo3, once imported in a process (another test file may have), patches gym.make's
    # TimeLimit there to add "TimeLimit.truncated": the sync envs here have it, the
    # workers' (new processes, as AsyncVectorEnv's) do not.
    b_info = {k: v for k, v in b[4].items() if k not in _RL_ZOO_KEYS or k in a[4]}
    assert a[4].keys() == b_info.keys(), (where, set(a[4]) ^ set(b_info))
    for k in a[4]:
        np.testing.assert_array_equal(np.asarray(a[4][k]), np.asarray(b[4][k]), err_msg=f"{where}: info {k}")


@pytest.mark.slow
def test_grouped_workers_give_exactly_what_a_sync_vector_env_gives():
    """Seeds, NEXT_STEP autoresets, a partial reset and the infos' masks: every value
    equal to Gymnasium's SyncVectorEnv on the same seeds and actions."""
    grouped = GroupedAsyncVectorEnv([make_image] * 5, num_workers=2)
    sync = gym.vector.SyncVectorEnv([make_image] * 5)
    try:
        assert [list(g) for g in grouped.groups] == [[0, 1, 2], [3, 4]]
        assert grouped.metadata["autoreset_mode"] == gym.vector.AutoresetMode.NEXT_STEP
        assert grouped.single_observation_space == sync.single_observation_space
        a, b = grouped.reset(seed=3), sync.reset(seed=3)
        for k in a[0]:
            np.testing.assert_array_equal(a[0][k], b[0][k])
        rng = np.random.default_rng(0)
        ended = 0
        for t in range(15):
            actions = rng.uniform(-1, 1, (5, 4)).astype(np.float32)
            ga, sa = grouped.step(actions), sync.step(actions)
            _assert_same(ga, sa, f"step {t}")
            ended += int(ga[3].sum())
        assert ended == 10 and ga[3].all()  # every episode ended on the last step
        # Reset right after: the reset sub-envs step next, the others autoreset as they would have.
        mask = np.array([True, False, False, True, False])
        a, b = grouped.reset(seed=9, options={"reset_mask": mask}), sync.reset(seed=9, options={"reset_mask": mask})
        for k in a[0]:
            np.testing.assert_array_equal(a[0][k], b[0][k])
        assert a[1].keys() == b[1].keys()
        for t in range(4):
            actions = rng.uniform(-1, 1, (5, 4)).astype(np.float32)
            _assert_same(grouped.step(actions), sync.step(actions), f"after the partial reset, step {t}")
        assert grouped.get_attr("max_kpa") == sync.get_attr("max_kpa")
        grouped.set_attr("max_kpa", [100.0, 90.0, 80.0, 70.0, 60.0])
        assert grouped.get_attr("max_kpa") == (100.0, 90.0, 80.0, 70.0, 60.0)
        assert len(grouped.call("render")) == 5
    finally:
        grouped.close()
        sync.close()


@pytest.mark.slow
def test_a_sub_env_error_is_raised_again_naming_its_worker_and_step_waits_for_a_reset():
    from softfinger_env.envs.workers import RemoteTraceback

    venv = GroupedAsyncVectorEnv([make_image] * 3, num_workers=2)
    try:
        venv.reset(seed=0)
        with pytest.raises(ValueError, match=r"action must be an array of shape \(4,\)") as err:
            venv.step(np.zeros((3, 3), np.float32))
        assert "raised in worker 0 (sub-envs 0-1)" in "\n".join(err.value.__notes__)
        assert isinstance(err.value.__cause__, RemoteTraceback) and "Traceback" in str(err.value.__cause__)
        # Some sub-envs may have stepped, others not: no step until every sub-env is reset.
        with pytest.raises(RuntimeError, match=r"a sub-env raised in step.*reset\(\) every sub-env"):
            venv.step(np.zeros((3, 4), np.float32))
        venv.reset(seed=1, options={"reset_mask": np.array([True, False, False])})
        with pytest.raises(RuntimeError, match="reset\\(\\) every sub-env"):
            venv.step(np.zeros((3, 4), np.float32))
        venv.reset(seed=1)
        obs, reward, *_ = venv.step(np.zeros((3, 4), np.float32))  # every answer was read: the pipes are in step
        assert reward.shape == (3,) and np.isfinite(reward).all()
        with pytest.raises(AttributeError):
            venv.get_attr("no_such_attribute")
        assert venv.get_attr("max_kpa") == (100.0, 100.0, 100.0)
        with pytest.raises(ValueError, match=r"call\('reset'\) would bypass"):
            venv.call("reset")
        assert len(venv.np_random_seed) == 3
    finally:
        venv.close()
    with pytest.raises(RuntimeError, match="closed"):
        venv.step(np.zeros((3, 4), np.float32))


@pytest.mark.slow
def test_a_dead_worker_is_named_with_its_sub_envs_and_close_does_not_hang():
    venv = GroupedAsyncVectorEnv([make_image] * 3, num_workers=2)
    venv.reset(seed=0)
    worker = venv.processes[1]
    os.kill(worker.pid, signal.SIGKILL)
    worker.join(timeout=30)
    with pytest.raises(RuntimeError, match=r"worker 1 \(sub-env 2; exit code -9, killed by signal 9\) of the vector env died"):
        venv.step(np.zeros((3, 4), np.float32))
    with pytest.raises(RuntimeError, match="worker 1 .* died"):  # and every later call: no answer is left unread
        venv.get_attr("max_kpa")
    t0 = time.perf_counter()
    venv.close()
    assert time.perf_counter() - t0 < 30
    assert not any(p.is_alive() for p in venv.processes)


@pytest.mark.slow
def test_make_perceived_vec_groups_sub_envs_into_workers_and_perceives_as_the_sync_path():
    kw = dict(perception_model="loop-A", max_episode_steps=5)
    grouped = make_perceived_vec("SoftFingerReach-v0", 3, num_workers=2, **kw)
    sync = make_perceived_vec("SoftFingerReach-v0", 3, vectorization_mode="sync", **kw)
    try:
        assert isinstance(grouped.env, GroupedAsyncVectorEnv) and grouped.env.num_workers == 2
        assert grouped.env.spec is None
        a, b = grouped.reset(seed=4), sync.reset(seed=4)
        np.testing.assert_array_equal(a[0]["markers"], b[0]["markers"])
        rng = np.random.default_rng(1)
        for t in range(7):
            actions = rng.uniform(-1, 1, (3, 4)).astype(np.float32)
            _assert_same(grouped.step(actions), sync.step(actions), f"step {t}")
    finally:
        grouped.close()
        sync.close()


def test_worker_counts_and_keywords_are_checked():
    assert check_num_workers(None, 1) == 1
    assert check_num_workers(3, 8) == 3
    for bad in (0, 9, 2.0, True, "2"):
        with pytest.raises(ValueError, match="num_workers must be an integer from 1 to the number of sub-envs \\(8\\)"):
            check_num_workers(bad, 8)
    for bad in (0, -1, "4", 2.5):
        with pytest.raises(ValueError, match=f"num_envs must be an integer >= 1, got {bad!r}"):
            check_num_workers(None, bad)
    with pytest.raises(ValueError, match="num_workers is for vectorization_mode='async'"):
        make_perceived_vec("SoftFingerReach-v0", 2, vectorization_mode="sync", num_workers=1)
    with pytest.raises(ValueError, match=r"takes vector_kwargs \['context', 'copy', 'daemon'\], not \['shared_memory'\]"):
        make_perceived_vec("SoftFingerReach-v0", 4, num_workers=2, vector_kwargs={"shared_memory": False})
    with pytest.raises(ValueError, match="at least one env function"):
        GroupedAsyncVectorEnv([])


def _sb3_vec(cls, n, seed, **kw):
    from stable_baselines3.common.env_util import make_vec_env

    return make_vec_env("softfinger_env:SoftFingerReach-v0", n_envs=n, seed=seed, vec_env_cls=cls,
                        env_kwargs={"obs_mode": "image", "max_episode_steps": 7}, vec_env_kwargs=kw)


def _assert_same_infos(a, b, where):
    assert len(a) == len(b) and [sorted(i) for i in a] == [sorted(i) for i in b], where
    for x, y in zip(a, b):
        for k in x:
            if k == "terminal_observation":
                for key in x[k]:
                    np.testing.assert_array_equal(x[k][key], y[k][key], err_msg=f"{where}: terminal {key}")
            elif k == "episode":  # Monitor's: return and length equal, "t" is wall time
                assert (x[k]["r"], x[k]["l"]) == (y[k]["r"], y[k]["l"]), where
            else:
                np.testing.assert_array_equal(np.asarray(x[k]), np.asarray(y[k]), err_msg=f"{where}: {k}")


@pytest.mark.slow
def test_sb3_grouped_workers_give_exactly_what_a_dummy_vec_env_gives():
    """SB3's auto-reset with terminal_observation, TimeLimit.truncated, reset_infos, seeds,
    and the attribute calls by index: equal to SB3's DummyVecEnv."""
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    from agents.workers import GroupedSubprocVecEnv

    grouped = _sb3_vec(GroupedSubprocVecEnv, 5, seed=3, num_workers=2)
    dummy = _sb3_vec(DummyVecEnv, 5, seed=3)
    try:
        assert [list(g) for g in grouped.groups] == [[0, 1, 2], [3, 4]]
        a, b = grouped.reset(), dummy.reset()
        for k in a:
            np.testing.assert_array_equal(a[k], b[k])
        _assert_same_infos(grouped.reset_infos, dummy.reset_infos, "reset")
        rng = np.random.default_rng(0)
        ended = 0
        for t in range(16):
            actions = rng.uniform(-1, 1, (5, 4)).astype(np.float32)
            (go, gr, gd, gi), (do, dr, dd, di) = grouped.step(actions), dummy.step(actions)
            for k in go:
                np.testing.assert_array_equal(go[k], do[k], err_msg=f"step {t}: {k}")
                assert go[k].dtype == do[k].dtype, (t, k)
            np.testing.assert_array_equal(gr, dr)
            np.testing.assert_array_equal(gd, dd)
            assert gr.dtype == dr.dtype and gd.dtype == dd.dtype
            _assert_same_infos(gi, di, f"step {t}")
            _assert_same_infos(grouped.reset_infos, dummy.reset_infos, f"step {t}'s resets")
            ended += int(gd.sum())
        assert ended == 10
        assert grouped.get_attr("max_kpa", indices=[4, 0]) == dummy.get_attr("max_kpa", indices=[4, 0])
        grouped.set_attr("max_kpa", 80.0, indices=[1, 3])
        assert grouped.get_attr("max_kpa") == [100.0, 80.0, 100.0, 80.0, 100.0]
        assert grouped.env_method("get_wrapper_attr", "control_dt_s", indices=3) == [0.033]
        assert grouped.env_is_wrapped(Monitor) == [True] * 5
        assert grouped.has_attr("max_kpa") and not grouped.has_attr("no_such_attribute")
        grouped.seed(11)
        dummy.seed(11)
        a, b = grouped.reset(), dummy.reset()
        for k in a:
            np.testing.assert_array_equal(a[k], b[k])
    finally:
        grouped.close()
        dummy.close()


@pytest.mark.slow
def test_sb3_grouped_workers_name_a_dead_worker_and_raise_an_env_error_again():
    from agents.workers import GroupedSubprocVecEnv

    venv = _sb3_vec(GroupedSubprocVecEnv, 3, seed=0, num_workers=2)
    venv.reset()
    with pytest.raises(ValueError, match=r"action must be an array of shape \(4,\)") as err:
        venv.step(np.zeros((3, 3), np.float32))
    assert "raised in worker 0 (envs 0-1)" in "\n".join(err.value.__notes__)
    with pytest.raises(RuntimeError, match=r"an env raised in step.*reset\(\) before the next step"):
        venv.step(np.zeros((3, 4), np.float32))
    venv.reset()
    venv.step(np.zeros((3, 4), np.float32))  # every answer was read
    assert venv.get_attr("max_kpa", indices=-1) == [100.0]
    worker = venv.processes[1]
    os.kill(worker.pid, signal.SIGKILL)
    worker.join(timeout=30)
    with pytest.raises(RuntimeError, match=r"worker 1 \(env 2; exit code -9, killed by signal 9\) of the vector env died"):
        venv.step(np.zeros((3, 4), np.float32))
    with pytest.raises(RuntimeError, match="worker 1 .* died"):  # not a stale answer from worker 0's pipe
        venv.get_attr("max_kpa", indices=[0])
    t0 = time.perf_counter()
    venv.close()
    assert time.perf_counter() - t0 < 30
    assert not any(p.is_alive() for p in venv.processes)


@pytest.mark.slow
def test_make_perceived_sb3_vec_groups_envs_into_workers_and_perceives_as_dummy_vec_env():
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    from agents.vec_env import make_perceived_sb3_vec
    from agents.workers import GroupedSubprocVecEnv, subprocess_vec_env
    from perception.runtime import available_cpus

    cls, kw = subprocess_vec_env(8)
    assert (cls, kw.get("num_workers")) == ((GroupedSubprocVecEnv, available_cpus()) if available_cpus() < 8
                                            else (SubprocVecEnv, None))
    assert subprocess_vec_env(2, num_workers=2)[0] is SubprocVecEnv
    env_kwargs = {"max_episode_steps": 5}
    grouped = make_perceived_sb3_vec("SoftFingerReach-v0", 3, seed=2, num_workers=2, perception_model="loop-A",
                                     env_kwargs=env_kwargs)
    dummy = make_perceived_sb3_vec("SoftFingerReach-v0", 3, seed=2, vec_env_cls=DummyVecEnv, perception_model="loop-A",
                                   env_kwargs=env_kwargs)
    try:
        assert isinstance(grouped.venv, GroupedSubprocVecEnv) and grouped.venv.num_workers == 2
        a, b = grouped.reset(), dummy.reset()
        np.testing.assert_array_equal(a["markers"], b["markers"])
        rng = np.random.default_rng(1)
        for t in range(7):
            actions = rng.uniform(-1, 1, (3, 4)).astype(np.float32)
            (go, gr, gd, gi), (do, dr, dd, di) = grouped.step(actions), dummy.step(actions)
            for k in go:
                np.testing.assert_array_equal(go[k], do[k], err_msg=f"step {t}: {k}")
            np.testing.assert_array_equal(gr, dr)
            np.testing.assert_array_equal(gd, dd)
            for x, y in zip(gi, di):
                np.testing.assert_array_equal(x["markers_pred_mm"], y["markers_pred_mm"])
                if "terminal_observation" in y:
                    np.testing.assert_array_equal(x["terminal_observation"]["markers"], y["terminal_observation"]["markers"])
    finally:
        grouped.close()
        dummy.close()
    with pytest.raises(ValueError, match="num_workers is for make_perceived_sb3_vec's own worker processes"):
        make_perceived_sb3_vec("SoftFingerReach-v0", 2, vec_env_cls=DummyVecEnv, num_workers=2)
    with pytest.raises(ValueError, match="takes num_workers as its own argument"):
        make_perceived_sb3_vec("SoftFingerReach-v0", 2, vec_env_kwargs={"num_workers": 1})


class _Tagged(gym.Wrapper):
    tag = "wrapped"


@pytest.mark.slow
def test_make_perceived_vec_wraps_grouped_sub_envs_as_make_vec_does():
    venv = make_perceived_vec("SoftFingerReach-v0", 3, num_workers=2, perception_model="loop-A", wrappers=[_Tagged],
                              vectorization_mode=gym.VectorizeMode.ASYNC)
    try:
        assert isinstance(venv.env, GroupedAsyncVectorEnv)
        assert venv.env.get_attr("tag") == ("wrapped",) * 3
    finally:
        venv.close()


class _TwoArgError(Exception):
    def __init__(self, what, code):
        super().__init__(f"{what} ({code})")


def test_an_exception_that_does_not_survive_pickling_travels_as_its_type_and_message():
    from softfinger_env.envs.workers import transportable_error

    try:
        raise _TwoArgError("the valve", 7)
    except _TwoArgError as exc:
        sent, trace = transportable_error(exc)
    assert sent == "_TwoArgError: the valve (7)" and "raise _TwoArgError" in trace
    try:
        raise ValueError("bad action")
    except ValueError as exc:
        sent, _ = transportable_error(exc)
    assert isinstance(sent, ValueError) and str(sent) == "bad action"


class _Locked(gym.Wrapper):
    def __init__(self, env):
        super().__init__(env)
        import threading

        self.lock = threading.Lock()  # cannot be pickled


def _make_locked():
    return _Locked(make_image())


@pytest.mark.slow
def test_an_answer_that_cannot_be_pickled_is_an_error_and_the_worker_serves_on():
    venv = GroupedAsyncVectorEnv([_make_locked] * 3, num_workers=2)
    try:
        venv.reset(seed=0)
        with pytest.raises(TypeError, match="pickle") as err:
            venv.get_attr("lock")
        assert "raised in worker 0 (sub-envs 0-1)" in "\n".join(err.value.__notes__)
        assert venv.get_attr("max_kpa") == (100.0, 100.0, 100.0)  # both workers alive, their pipes in step
        obs, reward, *_ = venv.step(np.zeros((3, 4), np.float32))
        assert np.isfinite(reward).all()
    finally:
        venv.close()
