"""The command line: user errors are one clear line and a non-zero exit, not a traceback."""

from __future__ import annotations

import pytest

from agents.cli import main


@pytest.mark.parametrize("argv, match", [
    (["train-perception", "--data", "/nonexistent/dataset", "--out", "OUT"], "/nonexistent/dataset"),
    (["export-onnx", "--weights", "no-such-model", "--out", "OUT/m.onnx"], "no-such-model"),
    (["collect", "--out", "OUT/d", "--n-samples", "-5"], "n_samples"),
    (["train-agent", "--out", "OUT/a", "--hyperparam", "gamma"], "KEY=VALUE"),
    (["train-agent", "--out", "OUT/a", "--hyperparam", "gama=0.9"], "'gama' is not a SAC keyword"),
    (["train-agent", "--out", "OUT/a", "--n-timesteps", "0"], "n_timesteps must be >= 1"),
    (["eval-agent", "--agent", "no-such-agent"], "no-such-agent"),
    (["eval-agent", "--agent", "open-loop", "--condition", "windy", "--table", "OUT/none.npz"], "windy"),
    (["sweep", "--out", "OUT/s", "--grid", "gamma=0.9"], "grid['gamma'] must be a non-empty list"),
    (["benchmark", "--out", "OUT/b", "--episodes", "0"], "episodes must be >= 1"),
])
def test_user_errors_are_one_line_on_stderr_with_exit_status_2(argv, match, tmp_path, capsys):
    argv = [a.replace("OUT", str(tmp_path)) for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "error:" in err and match in err and "Traceback" not in err


def test_debug_shows_the_traceback(tmp_path):
    with pytest.raises(Exception, match="no-such-model"):
        main(["--debug", "export-onnx", "--weights", "no-such-model", "--out", str(tmp_path / "m.onnx")])
