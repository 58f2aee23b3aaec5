"""The layout's rules: layers import downwards only, one environment class per file, and
every Python block of the README runs as written."""

from __future__ import annotations

import ast
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _imports(path: Path) -> list[str]:
    """Absolute module names imported by a file, relative imports resolved."""
    package = ".".join(path.relative_to(ROOT).with_suffix("").parts[:-1])
    if path.name == "__init__.py":
        package = ".".join(path.relative_to(ROOT).parts[:-1])
    names = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            names.append(module)
            # `from pkg import sub` may import a submodule: record pkg.sub too.
            names += [f"{module}.{a.name}" for a in node.names]
    return names


def _files(*parts: str) -> list[Path]:
    return sorted((ROOT.joinpath(*parts)).rglob("*.py"))


def _starts(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


def test_perception_imports_no_simulator_environment_or_agent():
    for path in _files("perception"):
        for name in _imports(path):
            for banned in ("mujoco", "gymnasium", "stable_baselines3", "softfinger_env", "agents"):
                assert not _starts(name, banned), f"{path.relative_to(ROOT)} imports {name}"


def test_the_simulation_knows_no_gymnasium_no_tasks_and_no_image_processing():
    for path in _files("softfinger_env", "sim"):
        for name in _imports(path):
            for banned in ("gymnasium", "softfinger_env.envs", "agents", "stable_baselines3"):
                assert not _starts(name, banned), f"{path.relative_to(ROOT)} imports {name}"
            if _starts(name, "perception"):
                # Shared vocabulary only: the direction names and label rule.
                assert name in ("perception", "perception.directions") or _starts(name, "perception.directions"), (
                    f"{path.relative_to(ROOT)} imports {name}"
                )


def test_only_the_package_root_reaches_into_the_environments_from_outside_them():
    for path in _files("softfinger_env"):
        rel = path.relative_to(ROOT)
        if rel.parts[1] == "envs" or rel == Path("softfinger_env/__init__.py"):
            continue
        for name in _imports(path):
            assert not _starts(name, "softfinger_env.envs"), f"{rel} imports {name}"


def test_softfinger_env_imports_nothing_from_agents():
    for path in _files("softfinger_env"):
        for name in _imports(path):
            assert not _starts(name, "agents"), f"{path.relative_to(ROOT)} imports {name}"


def test_one_environment_class_per_file():
    import softfinger_env  # noqa: F401
    from softfinger_env.envs import SoftFingerEnv

    for path in _files("softfinger_env", "envs"):
        module = ".".join(path.relative_to(ROOT).with_suffix("").parts)
        mod = __import__(module, fromlist=["_"])
        own = [
            name for name, obj in vars(mod).items()
            if isinstance(obj, type) and issubclass(obj, SoftFingerEnv) and obj.__module__ == module
        ]
        assert len(own) <= 1, f"{path.relative_to(ROOT)} defines {own}"


def _python_blocks() -> list[str]:
    text = (ROOT / "README.md").read_text()
    return re.findall(r"```python\n(.*?)```", text, flags=re.S)


def test_the_readme_has_python_blocks():
    assert len(_python_blocks()) >= 3


@pytest.mark.slow
@pytest.mark.parametrize("index", range(len(_python_blocks())))
def test_every_python_block_of_the_readme_runs_as_written(index):
    # From the repository root, where a reader of the README runs them.
    code = _python_blocks()[index]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, f"README python block {index} failed:\n{code}\n{proc.stderr[-3000:]}"


def test_every_benchmark_script_imports_and_documents_its_command(monkeypatch):
    """Benchmarks are run by hand, not by CI: importing each (its `main` guarded) catches a
    script left behind by a rename in the packages before a user does."""
    import importlib.util

    scripts = sorted((ROOT / "benchmarks").glob("*.py"))
    assert len(scripts) >= 10
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))  # as `python benchmarks/x.py` has it
    for path in scripts:
        spec = importlib.util.spec_from_file_location(f"_bench_{path.stem}", path)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        assert module.__doc__ and f"python benchmarks/{path.name}" in module.__doc__, path.name
