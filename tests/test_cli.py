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
    (["eval-agent", "--agent", "sac-reach-perception", "--damping", "1.25"], "--damping is the closed loop's"),
    (["eval-agent", "--agent", "closed-loop", "--damping", "-1", "--table", "OUT/none.npz"], "damping must be"),
    (["eval-agent", "--agent", "open-loop", "--uncertainty-floor-mm", "0.25"], "--uncertainty-floor-mm is the closed loop's"),
    (["eval-agent", "--agent", "closed-loop", "--uncertainty-floor-mm", "-1"], "--uncertainty-floor-mm must be a finite"),
    (["eval-agent", "--agent", "closed-loop", "--uncertainty-floor-mm", "nan"], "--uncertainty-floor-mm must be a finite"),
    (["eval-agent", "--agent", "closed-loop", "--uncertainty-floor-mm", "inf"], "--uncertainty-floor-mm must be a finite"),
    (["sweep", "--out", "OUT/s", "--grid", "gamma=0.9"], "grid['gamma'] must be a non-empty list"),
    (["benchmark", "--out", "OUT/b", "--episodes", "0"], "episodes must be >= 1"),
    (["benchmark", "--out", "OUT/b", "--controllers", "open-loop"], "controllers must be among"),
])
def test_user_errors_are_one_line_on_stderr_with_exit_status_2(argv, match, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)  # commands without --out write under ./runs
    argv = [a.replace("OUT", str(tmp_path)) for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "error:" in err and match in err and "Traceback" not in err


@pytest.mark.parametrize("flag, floor", [([], 0.25), (["--uncertainty-floor-mm", "0"], None),
                                         (["--uncertainty-floor-mm", "0.5"], 0.5)])
def test_eval_agent_gives_the_closed_loop_its_floor_and_records_it(flag, floor, tmp_path, capsys):
    import json

    from agents.scripted import SteadyStateTable

    table = tmp_path / "table.npz"
    SteadyStateTable.build(n=5).save(table)
    out = tmp_path / "eval"
    argv = ["eval-agent", "--agent", "closed-loop", "--obs-mode", "state", "--n", "1", "--damping", "1.25",
            "--table", str(table), "--out", str(out), *flag]
    assert main(argv) == 0
    ran = json.loads((out / "eval_agent.json").read_text())["controller"]
    assert ran["uncertainty_floor_mm"] == floor and ran["damping"] == 1.25
    # True markers carry no predicted error: a floor asked for there is said to do nothing.
    assert ("weighed equally" in capsys.readouterr().err) == (flag[-1:] == ["0.5"])


def test_debug_shows_the_traceback(tmp_path):
    with pytest.raises(Exception, match="no-such-model"):
        main(["--debug", "export-onnx", "--weights", "no-such-model", "--out", str(tmp_path / "m.onnx")])


def test_every_command_has_an_example_in_its_help(capsys):
    from agents.cli import EXAMPLES, build_parser

    sub = next(a for a in build_parser()._actions if a.dest == "command")
    assert set(sub.choices) == set(EXAMPLES)
    for name in sub.choices:
        with pytest.raises(SystemExit) as exit_:
            main([name, "--help"])
        assert exit_.value.code == 0
        text = capsys.readouterr().out
        assert f"example:\n  softfinger {name} " in text and "--out" in text, name


def test_without_out_each_run_gets_a_new_folder_with_its_config(tmp_path, monkeypatch, capsys):
    import json

    from agents.scripted import SteadyStateTable

    table = tmp_path / "table.npz"
    SteadyStateTable.build(n=5).save(table)
    monkeypatch.chdir(tmp_path)
    argv = ["demo", "--seconds", "0.1", "--segments", "circle", "--no-gif", "--no-progress", "--table", str(table)]
    assert main(argv) == 0
    assert main(argv) == 0
    folders = sorted((tmp_path / "runs").iterdir())
    assert len(folders) == 2 and all(f.name.startswith("demo-") for f in folders)
    for f in folders:
        runs = json.loads((f / "command.json").read_text())["runs"]
        assert len(runs) == 1 and runs[0]["options"]["seconds"] == 0.1 and runs[0]["options"]["out"] == str(f.relative_to(tmp_path))
        assert (f / "demo.mp4").is_file() and (f / "summary.json").is_file()
    out = capsys.readouterr()
    assert "output in runs/demo-" in out.err and "already complete" not in out.out
    # The same --out again: complete, nothing redone, one more entry in command.json.
    assert main([*argv, "--out", str(folders[0])]) == 0
    assert "already complete" in capsys.readouterr().out
    assert len(json.loads((folders[0] / "command.json").read_text())["runs"]) == 2


def test_a_user_error_leaves_no_empty_folder_behind(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["collect", "--n", "-5"]) == 2
    assert "n_samples" in capsys.readouterr().err
    assert list((tmp_path / "runs").iterdir()) == []


def test_eval_perception_reads_the_environments_default_perception_unless_told_and_records_it(tmp_path, monkeypatch):
    import json

    import agents.cli as cli
    from perception.inference import BendingPerception
    from softfinger_env.envs.perceived import DEFAULT_PERCEPTION_MODEL

    ran = []
    monkeypatch.setattr(cli, "_eval", lambda args: ran.append(list(args.weights)) or 0)
    assert main(["eval-perception", "--rollouts", "--out", str(tmp_path / "a")]) == 0
    assert main(["eval-perception", "--out", str(tmp_path / "f")]) == 0
    assert main(["eval-perception", "--weights", "default-B", "--out", str(tmp_path / "b")]) == 0
    assert ran == [[DEFAULT_PERCEPTION_MODEL, "default-A", "default-B"], list(cli.FRAME_ONLY_EVAL_WEIGHTS), ["default-B"]]
    # Fresh frames carry no chamber pressures: their default reads none (_eval refuses those that do).
    assert not any(BendingPerception.load(w).reads_pressure for w in cli.FRAME_ONLY_EVAL_WEIGHTS)
    recorded = json.loads((tmp_path / "a" / "command.json").read_text())["runs"][0]["options"]
    assert recorded["weights"] == ran[0] and "resolve" not in recorded


def test_collect_passes_its_stiffness_range_and_refuses_it_outside_loop_mode(tmp_path, monkeypatch, capsys):
    import softfinger_env.datagen.collect as collect_mod

    got = []
    monkeypatch.setattr(collect_mod, "collect", lambda out, cfg, finger: got.append(cfg) or out)
    assert main(["collect", "--mode", "loop", "--stiffness", "0.7", "0.9", "--n", "10", "--out", str(tmp_path / "d")]) == 0
    assert got[0].stiffness_scale == (0.7, 0.9) and got[0].mode == "loop"
    assert main(["collect", "--stiffness", "0.7", "0.9", "--out", str(tmp_path / "p")]) == 2
    assert "--stiffness LO HI applies to --mode loop" in capsys.readouterr().err and len(got) == 1
    assert main(["collect", "--mode", "loop", "--stiffness", "0.9", "0.7", "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert "collect --stiffness LO HI" in err and "got (0.9, 0.7)" in err and "randomize" not in err
