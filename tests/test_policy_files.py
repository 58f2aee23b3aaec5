"""A model file someone sent you is loaded without unpickling anything from it
(agents.policy_files): its pickled attributes are parsed, not run, and remade."""

from __future__ import annotations

import io
import json
import pickle
import shutil
import sys
import zipfile

import numpy as np
import pytest
import torch
from stable_baselines3 import SAC

from agents.cli import main
from agents.policy_files import PolicyFileError, parse, rewrite_model_file, saved_attributes
from agents.training import POLICIES_DIR, algo_kwargs, load_agent

SHIPPED = POLICIES_DIR / "sac_reach_perception.zip"


def _with_entry(tmp_path, key, blob, name="sent", member=None):
    """A copy of the shipped policy (and its metadata) whose saved `key` is the pickle
    `blob` (or, with `member`, whose zip member of that name is `blob`)."""
    return rewrite_model_file(SHIPPED, tmp_path / f"{name}.zip", **(
        {"members": {member: blob}} if member is not None else {"pickled": {key: blob}}))


class _Opens:
    """Unpickles as open(path, "w"): creates a file, as any crafted call could do worse."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return open, (self.path, "w")


def test_the_shipped_policy_loads_remade_and_acts_as_sb3_loads_it():
    custom = saved_attributes(SHIPPED, "sac")
    assert {"observation_space", "action_space", "policy_class", "train_freq"} <= set(custom)
    ours, theirs = load_agent("sac-reach-perception"), SAC.load(SHIPPED, device="cpu")
    assert ours.observation_space == theirs.observation_space and ours.action_space == theirs.action_space
    assert ours.train_freq == theirs.train_freq and type(ours.policy) is type(theirs.policy)
    obs = {k: np.clip(v, -0.5, 0.5).astype(ours.observation_space[k].dtype)
           for k, v in ours.observation_space.sample().items()}
    np.testing.assert_array_equal(ours.predict(obs, deterministic=True)[0], theirs.predict(obs, deterministic=True)[0])


@pytest.mark.filterwarnings("ignore::ResourceWarning")  # the file SB3's loader leaves open
def test_a_file_that_would_run_a_call_is_refused_and_nothing_runs(tmp_path):
    marker = tmp_path / "ran"
    sent = _with_entry(tmp_path, "observation_space", pickle.dumps(_Opens(marker)))
    with pytest.raises(PolicyFileError, match=r"its saved 'observation_space' holds a space of an unknown form; "
                                              r"SB3's own loader would unpickle it.*trust_code=True"):
        load_agent(sent)
    assert not marker.exists()
    # What SB3's own loader does with such a file: it runs the call.
    lr = _with_entry(tmp_path, "lr_schedule", pickle.dumps(_Opens(marker)), name="lr")
    SAC.load(lr, device="cpu")  # SB3 remakes the schedule, so nothing shows that a file was opened
    assert marker.exists()
    marker.unlink()
    load_agent(lr)  # an attribute that is not read is not parsed either
    assert not marker.exists()


def test_eval_agent_refuses_it_in_one_line(tmp_path, capsys):
    sent = _with_entry(tmp_path, "action_space", pickle.dumps(_Opens(tmp_path / "ran")))
    assert main(["eval-agent", "--agent", str(sent), "--n", "1", "--out", str(tmp_path / "ev")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "'action_space' holds a space of an unknown form" in err and "--trust-code" in err
    assert not (tmp_path / "ran").exists()


def test_a_lambda_is_code_and_loads_only_when_trusted(tmp_path):
    import cloudpickle

    sent = _with_entry(tmp_path, "learning_rate", cloudpickle.dumps(lambda progress_remaining: 3e-4))
    with pytest.raises(PolicyFileError, match=r"'learning_rate' holds a schedule of an unknown form \(a schedule "
                                              r"written as a function is code\)"):
        load_agent(sent)
    assert load_agent(sent, trust_code=True).lr_schedule(1.0) == pytest.approx(3e-4)


def test_rl_zoo_linear_schedules_save_as_classes_and_are_remade(tmp_path):
    lr = algo_kwargs("sac", {"learning_rate": "lin_0.001"})["learning_rate"]
    assert [lr(1.0), lr(0.5), lr(0.0)] == pytest.approx([1e-3, 5e-4, 0.0])
    remade = saved_attributes(_with_entry(tmp_path, "learning_rate", pickle.dumps(lr)), "sac")["learning_rate"]
    assert type(remade) is type(lr) and remade(0.25) == pytest.approx(2.5e-4)


@pytest.mark.parametrize("damage", ["not a zip", "no data", "bad json", "bad pickle"])
def test_damaged_files_say_what_is_wrong(tmp_path, damage):
    path = tmp_path / "m.zip"
    if damage == "not a zip":
        path.write_bytes(b"PK\x03\x04 truncated")
        want = r"is not a readable SB3 model file \(BadZipFile"
    elif damage == "no data":
        with zipfile.ZipFile(path, "w") as z:
            z.writestr("policy.pth", b"")
        want = r"is not a readable SB3 model file \(KeyError"
    elif damage == "bad json":
        with zipfile.ZipFile(path, "w") as z:
            z.writestr("data", "{")
        want = "its saved attributes are not JSON"
    else:
        path = _with_entry(tmp_path, "observation_space", pickle.dumps(1.0)[:-3])
        want = r"its saved 'observation_space'(: a pickle without its end| has an unexpected form)"
    with pytest.raises(PolicyFileError, match=want):
        saved_attributes(path, "sac")


def _text(x):
    b = x.encode()
    return b"X" + len(b).to_bytes(4, "little") + b


def test_what_earlier_restricted_unpicklers_let_through_is_refused(tmp_path):
    """Found in review: BUILD on a class (rewriting ActionNoise's subclass hook for the
    whole process), a file naming a module whose import runs it, a REDUCE whose
    arguments are an array (the start of a numpy memory-corruption chain), and an object
    dtype over raw bytes."""
    from stable_baselines3.common.noise import ActionNoise

    hook = (b"\x80\x02cstable_baselines3.common.noise\nActionNoise\n"
            b"N}" + _text("__subclasshook__") + b"cnumpy._core.numeric\n_frombuffer\ns\x86b.")
    with pytest.raises(PolicyFileError, match=r"sets the state of something it did not construct"):
        parse(hook)
    assert "__subclasshook__" not in vars(ActionNoise)
    with pytest.raises(PolicyFileError, match=r"'observation_space' holds a space of an unknown form"):
        saved_attributes(_with_entry(tmp_path, "observation_space", b"\x80\x02cnumpy.f2py.__main__\nmain\n."), "sac")
    assert "numpy.f2py.__main__" not in sys.modules
    not_a_tuple = b"\x80\x02cnumpy\ndtype\n]R."  # dtype(*[]) : REDUCE over a list
    with pytest.raises(PolicyFileError, match=r"REDUCE with arguments that are not a tuple"):
        parse(not_a_tuple)
    from gymnasium import spaces

    box = spaces.Box(0.0, 1.0, (2,))
    box.low = np.zeros(2, dtype=object)  # an object array: its elements would be pointers
    with pytest.raises(PolicyFileError, match=r"holds a numpy dtype 'O8', not a plain number type"):
        saved_attributes(_with_entry(tmp_path, "observation_space", pickle.dumps(box), name="obj"), "sac")


def test_only_the_algorithms_own_attributes_files_and_variables_are_let_through(tmp_path):
    with pytest.raises(PolicyFileError, match=r"its saved 'extra_note' is a pickled attribute SB3's SAC, TD3, PPO"):
        saved_attributes(_with_entry(tmp_path, "extra_note", pickle.dumps(0.5)), "sac")
    buf = io.BytesIO()
    torch.save({"log_ent_coef": torch.zeros(1), "log_ent_coef.__class__": torch.zeros(1)}, buf)
    with pytest.raises(PolicyFileError, match=r"pytorch_variables.pth holds \['log_ent_coef', 'log_ent_coef.__class__'\]"):
        saved_attributes(_with_entry(tmp_path, None, buf.getvalue(), name="vars", member="pytorch_variables.pth"), "sac")
    with pytest.raises(PolicyFileError, match=r"holds \['actor.optimizer.pth', 'critic.optimizer.pth', "
                                              r"'ent_coef_optimizer.pth'\], which an SB3 PPO file does not"):
        saved_attributes(SHIPPED, "ppo")


def _with_plain(tmp_path, key, value, name):
    return rewrite_model_file(SHIPPED, tmp_path / f"{name}.zip", attributes={key: value})


@pytest.mark.parametrize("key, value, want", [
    ("env", "this:Nothing-v0", r"set 'env', which SB3 never saves"),  # gym.make would import `this`
    ("device", "meta", r"set 'device', which SB3 never saves"),
    ("predict", 1, r"set 'predict', a method of SAC"),
    ("buffer_size", 10**13, r"buffer_size is 10000000000000; this reader takes integers in 1-10000000"),
])
def test_plain_attributes_that_would_replace_what_sb3_builds_are_refused(tmp_path, key, value, want):
    with pytest.raises(PolicyFileError, match=want):
        saved_attributes(_with_plain(tmp_path, key, value, key), "sac")


def test_metadata_wrappers_must_be_wrapper_classes_of_trusted_modules(tmp_path):
    """The metadata beside a model names the env wrapper it was trained in; a chain of
    other callables there would run anything (`str(env)` handed to `subprocess.run`)."""
    sent = tmp_path / "w.zip"
    shutil.copy(SHIPPED, sent)
    meta = json.loads(SHIPPED.with_suffix(".json").read_text())
    meta["env_wrapper"] = ["builtins.str", {"subprocess.run": {"executable": "/bin/sh", "input": "touch ran"}}]
    sent.with_suffix(".json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"its env_wrapper names 'builtins.str', which is not a gymnasium.Wrapper"):
        load_agent(sent)
    meta["env_wrapper"] = ["agents.wrappers.MarkerVelocity", {"gymnasium.wrappers.TimeLimit": {"max_episode_steps": 5}}]
    sent.with_suffix(".json").write_text(json.dumps(meta))
    assert load_agent(sent).softfinger["env_wrapper"][0] == "agents.wrappers.MarkerVelocity"


@pytest.mark.parametrize("bomb", ["deep key", "doubling key", "doubling value", "huge space", "many opcodes"])
def test_tiny_files_cannot_exhaust_memory_or_time(tmp_path, bomb):
    if bomb == "deep key":  # hash() of a tuple nested 10^5 deep recurses in C
        blob = b"\x80\x02}" + b")" + b"\x85" * 100_000 + b"Ns."
        want = r"a dict key or set item that is not a plain value"
    elif bomb in ("doubling key", "doubling value"):  # DUP + TUPLE2 doubles a shared tuple 60 times
        body = b"N" + b"\x32\x86" * 60
        blob = (b"\x80\x02}" + body + b"Ns." if bomb == "doubling key"
                else b"\x80\x02}" + _text("net_arch") + body + b"s.")
        want = (r"a dict key or set item that is not a plain value" if bomb == "doubling key"
                else r"expands to more than 100000 values")
    elif bomb == "huge space":
        from gymnasium import spaces

        blob = pickle.dumps(spaces.Discrete(10**9))
        want = r"holds a space of size 1000000000"
    else:
        blob = b"\x80\x02" + b"N0" * 150_000 + b"N."
        want = r"more than 200000 pickle opcodes"
    key = "observation_space" if bomb == "huge space" else "policy_kwargs"
    with pytest.raises(PolicyFileError, match=want):
        saved_attributes(_with_entry(tmp_path, key, blob), "sac")


def test_malformed_pickles_and_odd_variables_are_policy_file_errors(tmp_path):
    for blob in (b"\x80\x020.", b"\x80\x02(1.", b"\x80\x02b.", b"\x80\x02\x94."):  # pops, marks, builds, memoizes nothing
        with pytest.raises(PolicyFileError):
            saved_attributes(_with_entry(tmp_path, "policy_kwargs", blob), "sac")
    buf = io.BytesIO()
    torch.save(torch.zeros(()), buf)
    with pytest.raises(PolicyFileError, match=r"pytorch_variables.pth holds Tensor, not SAC's own variables"):
        saved_attributes(_with_entry(tmp_path, None, buf.getvalue(), name="v", member="pytorch_variables.pth"), "sac")


@pytest.mark.parametrize("unit", [
    b"cstable_baselines3.common.type_aliases\nTrainFrequencyUnit\nX\x04\x00\x00\x00step\x85R",  # Python 3.11.7: cls(value)
    b"cbuiltins\ngetattr\ncstable_baselines3.common.type_aliases\nTrainFrequencyUnit\nX\x04\x00\x00\x00STEP\x86R",  # 3.11.2
])
def test_the_train_frequency_reads_as_either_python_pickles_its_enum(tmp_path, unit):
    from stable_baselines3.common.type_aliases import TrainFreq, TrainFrequencyUnit

    blob = b"\x80\x02cstable_baselines3.common.type_aliases\nTrainFreq\nK\x01" + unit + b"\x86\x81."
    remade = saved_attributes(_with_entry(tmp_path, "train_freq", blob), "sac")["train_freq"]
    assert remade == TrainFreq(1, TrainFrequencyUnit.STEP)
