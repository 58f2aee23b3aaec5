"""A model file someone sent you is read without running code from it (agents.policy_files)."""

from __future__ import annotations

import base64
import json
import pickle
import shutil
import zipfile

import numpy as np
import pytest
from stable_baselines3 import SAC

from agents.cli import main
from agents.policy_files import PolicyFileError, saved_data
from agents.training import POLICIES_DIR, algo_kwargs, load_agent

SHIPPED = POLICIES_DIR / "sac_reach_perception.zip"


def _with_entry(tmp_path, key, blob, name="sent"):
    """A copy of the shipped policy (and its metadata) whose saved `key` is the pickle `blob`."""
    out = tmp_path / f"{name}.zip"
    with zipfile.ZipFile(SHIPPED) as src, zipfile.ZipFile(out, "w") as dst:
        for item in src.infolist():
            data = src.read(item.filename)
            if item.filename == "data":
                entries = json.loads(data)
                entries[key] = {":type:": "<class 'object'>", ":serialized:": base64.b64encode(blob).decode()}
                data = json.dumps(entries).encode()
            dst.writestr(item, data)
    shutil.copy(SHIPPED.with_suffix(".json"), out.with_suffix(".json"))
    return out


class _Opens:
    """Unpickles as open(path, "w"): creates a file, as any crafted call could do worse."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return open, (self.path, "w")


def test_the_shipped_policy_loads_without_unpickling_code_and_acts_as_sb3_loads_it():
    data, pickled = saved_data(SHIPPED)
    assert {"observation_space", "action_space", "lr_schedule", "policy_class"} <= pickled
    assert data["gamma"] == 0.9 and data["lr_schedule"](0.5) == pytest.approx(3e-4)
    ours, theirs = load_agent("sac-reach-perception"), SAC.load(SHIPPED, device="cpu")
    obs = {k: np.asarray(v) for k, v in ours.observation_space.sample().items()}
    for k in obs:
        obs[k] = np.clip(obs[k], -0.5, 0.5).astype(ours.observation_space[k].dtype)
    np.testing.assert_array_equal(ours.predict(obs, deterministic=True)[0], theirs.predict(obs, deterministic=True)[0])


@pytest.mark.filterwarnings("ignore::ResourceWarning")  # the file SB3's loader leaves open
def test_a_file_that_would_run_a_call_is_refused_before_it_runs(tmp_path):
    marker = tmp_path / "ran"
    sent = _with_entry(tmp_path, "lr_schedule", pickle.dumps(_Opens(marker)))
    with pytest.raises(PolicyFileError, match=r"its saved 'lr_schedule' names io\.open, which loading would "
                                              r"import and run.*trust_code=True"):
        load_agent(sent)
    assert not marker.exists()
    # What SB3's own loader does with the same file: it runs the call.
    SAC.load(sent, device="cpu")  # SB3 remakes the schedule, so nothing shows that a file was opened
    assert marker.exists()


def test_eval_agent_refuses_it_in_one_line(tmp_path, capsys):
    sent = _with_entry(tmp_path, "observation_space", pickle.dumps(_Opens(tmp_path / "ran")))
    assert main(["eval-agent", "--agent", str(sent), "--n", "1", "--out", str(tmp_path / "ev")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "'observation_space' names io.open" in err and "--trust-code" in err
    assert not (tmp_path / "ran").exists()


def test_a_lambda_is_code_and_loads_only_when_trusted(tmp_path):
    import cloudpickle

    sent = _with_entry(tmp_path, "lr_schedule", cloudpickle.dumps(lambda progress_remaining: 3e-4))
    with pytest.raises(PolicyFileError, match=r"'lr_schedule' names cloudpickle\."):
        load_agent(sent)
    assert load_agent(sent, trust_code=True).lr_schedule(1.0) == pytest.approx(3e-4)


def test_rl_zoo_linear_schedules_save_as_classes_so_the_model_loads_safely(tmp_path):
    kw = algo_kwargs("sac", {"learning_rate": "lin_0.001"})
    lr = kw["learning_rate"]
    assert [lr(1.0), lr(0.5), lr(0.0)] == pytest.approx([1e-3, 5e-4, 0.0])
    blob = pickle.dumps(lr)
    assert saved_data(_with_entry(tmp_path, "learning_rate", blob))[0]["learning_rate"](0.25) == pytest.approx(2.5e-4)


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
        path = _with_entry(tmp_path, "lr_schedule", pickle.dumps(1.0)[:-3])
        want = r"its saved 'lr_schedule' cannot be read \(UnpicklingError"
    with pytest.raises(PolicyFileError, match=want):
        saved_data(path)


def _text(x):
    b = x.encode()
    return b"X" + len(b).to_bytes(4, "little") + b


def test_a_class_cannot_be_rewritten_by_the_file(tmp_path):
    """BUILD on a class object would set its attributes for the whole process (here a
    subclass hook that makes every class pass an issubclass check); it is refused."""
    from stable_baselines3.common.noise import ActionNoise

    hook = (b"\x80\x02cstable_baselines3.common.noise\nActionNoise\n"
            b"N}" + _text("__subclasshook__") + b"cnumpy._core.numeric\n_frombuffer\ns\x86b.")
    with pytest.raises(PolicyFileError, match=r"sets attributes on ActionNoise, which would change it for the whole process"):
        load_agent(_with_entry(tmp_path, "lr_schedule", hook))
    assert "__subclasshook__" not in vars(ActionNoise)


def test_nothing_is_imported_because_a_file_names_it(tmp_path):
    """Importing a module runs it (numpy.f2py.__main__ runs f2py on the process's argv)."""
    import sys

    named = b"\x80\x02cnumpy.f2py.__main__\nmain\n."
    with pytest.raises(PolicyFileError, match=r"names numpy\.f2py\.__main__\.main"):
        saved_data(_with_entry(tmp_path, "lr_schedule", named))
    assert "numpy.f2py.__main__" not in sys.modules
    # A class re-exported by an allowed package is not that package's own (subprocess.Popen).
    for module in ("subprocess", "stable_baselines3.common.utils"):
        blob = b"\x80\x02c" + module.encode() + b"\nPopen\n."
        with pytest.raises(PolicyFileError, match=r"names " + module.replace(".", r"\.") + r"\.Popen"):
            saved_data(_with_entry(tmp_path, "lr_schedule", blob, name=module))
