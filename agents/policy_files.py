"""Reading a Stable-Baselines3 model file without running code from it.

An SB3 `.zip` keeps the model's weights as tensors (read with `torch.load(weights_only=True)`)
and its other attributes as JSON, where what JSON cannot hold (the spaces, the policy
class, the learning-rate schedule, the replay buffer's class) is a base64 cloudpickle.
`SAC.load` unpickles those with `cloudpickle.loads`, which runs whatever a crafted file
names: a policy someone sent you could run any command as it loads. `saved_data` reads
them with an unpickler that imports and calls only what such entries are made of
(gymnasium spaces, numpy arrays and generators, SB3's policy, buffer, noise and schedule
classes, torch activations and optimisers, this package's feature extractors) and
refuses anything else, naming the entry and the global; `load_agent` hands the result to
SB3 as `custom_objects`, so SB3 unpickles nothing itself. A file that holds code (a
lambda schedule, a class defined in a script) loads only with `trust_code=True`.
"""

from __future__ import annotations

import base64
import importlib
import io
import json
import os
import pickle
import zipfile
from pathlib import Path
from typing import Any


class PolicyFileError(ValueError):
    """A model file that cannot be read safely, or not at all."""


# Modules whose globals a saved entry may name (prefixes end with a dot); anything else is
# refused before it is imported, since importing a module runs it.
_MODULES = ("collections", "copyreg", "builtins", "numpy", "numpy.", "gymnasium.spaces", "gymnasium.spaces.",
            "stable_baselines3.", "torch.nn.", "torch.optim", "torch.optim.", "agents.", "softfinger_env.",
            "perception.")

# Functions (not classes) that numpy's and copyreg's own pickles call to rebuild arrays,
# dtypes and random generators.
_FUNCTIONS = {
    ("numpy._core.multiarray", "_reconstruct"), ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "scalar"), ("numpy.core.multiarray", "scalar"),
    ("numpy._core.numeric", "_frombuffer"), ("numpy.core.numeric", "_frombuffer"),
    ("numpy.random._pickle", "__generator_ctor"), ("numpy.random._pickle", "__bit_generator_ctor"),
    ("numpy.random._pickle", "__randomstate_ctor"), ("numpy.random.bit_generator", "__pyx_unpickle_SeedSequence"),
    ("copyreg", "_reconstructor"),
}
_BUILTINS = {"set", "frozenset", "slice", "complex", "bytearray", "range", "object", "tuple", "list", "dict",
             "int", "float", "bool", "str", "bytes"}


def _allowed_class(obj: Any) -> bool:
    """Classes whose construction does nothing but build data: spaces, arrays, dtypes,
    generators, SB3's policies, buffers, noise, schedules and train-frequency types, torch
    modules and optimisers, feature extractors."""
    import enum

    import gymnasium as gym
    import numpy as np
    import torch
    from stable_baselines3.common import utils as sb3_utils
    from stable_baselines3.common.buffers import BaseBuffer
    from stable_baselines3.common.noise import ActionNoise
    from stable_baselines3.common.policies import BasePolicy
    from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
    from stable_baselines3.common.type_aliases import TrainFreq, TrainFrequencyUnit

    if not isinstance(obj, type):
        return False
    if obj is np.memmap or (isinstance(obj, type) and issubclass(obj, np.memmap)):
        return False  # opens (and can create) a file
    schedules = tuple(getattr(sb3_utils, n) for n in ("FloatSchedule", "ConstantSchedule", "LinearSchedule")
                      if hasattr(sb3_utils, n))
    data = (gym.spaces.Space, np.ndarray, np.dtype, np.generic, np.random.BitGenerator, np.random.SeedSequence,
            np.random.Generator, np.random.RandomState, BasePolicy, BaseBuffer, ActionNoise, BaseFeaturesExtractor,
            torch.nn.Module, torch.optim.Optimizer, TrainFreq, TrainFrequencyUnit, enum.Enum) + schedules
    return issubclass(obj, data)


class _SafeUnpickler(pickle.Unpickler):
    def __init__(self, file: io.BytesIO, key: str, where: str) -> None:
        super().__init__(file)
        self.key, self.where = key, where

    def _refuse(self, what: str) -> PolicyFileError:
        return PolicyFileError(
            f"{self.where}: its saved {self.key!r} names {what}, which loading would import and run; an SB3 model "
            "file holds only spaces, arrays, schedules and policy, buffer and noise classes. Load it with "
            "load_agent(..., trust_code=True) (eval-agent --trust-code) only if you trust whoever made it")

    def find_class(self, module: str, name: str) -> Any:
        if not any(module == m or (m.endswith(".") and module.startswith(m)) for m in _MODULES):
            raise self._refuse(f"{module}.{name}")
        if module == "builtins":
            if name not in _BUILTINS:
                raise self._refuse(f"{module}.{name}")
            return super().find_class(module, name)
        if (module, name) in _FUNCTIONS:
            return super().find_class(module, name)
        try:
            obj = getattr(importlib.import_module(module), name)
        except (ImportError, AttributeError) as exc:
            raise PolicyFileError(f"{self.where}: its saved {self.key!r} names {module}.{name}, which this "
                                  f"installation lacks ({exc})") from exc
        if module == "collections" and name in ("OrderedDict", "deque"):
            return obj
        if not _allowed_class(obj):
            raise self._refuse(f"{module}.{name}")
        return obj

    def persistent_load(self, pid: Any) -> Any:
        raise self._refuse(f"a persistent object {pid!r}")


def saved_data(path: str | os.PathLike[str], trust_code: bool = False) -> tuple[dict[str, Any], set[str]]:
    """The attributes saved in an SB3 model `.zip` (its "data" entry) and the names of those
    that were pickled, each unpickled without importing or calling anything but what such
    entries are made of (`trust_code`: with cloudpickle, as SB3 itself does)."""
    p = Path(path)
    try:
        with zipfile.ZipFile(p) as z:
            raw = z.read("data").decode()
    except (zipfile.BadZipFile, KeyError, OSError, UnicodeDecodeError) as exc:
        raise PolicyFileError(f"{p} is not a readable SB3 model file ({exc.__class__.__name__}: {exc})") from exc
    try:
        entries = json.loads(raw)
    except json.JSONDecodeError as exc:
        raise PolicyFileError(f"{p}: its saved attributes are not JSON ({exc})") from exc
    if not isinstance(entries, dict):
        raise PolicyFileError(f"{p}: its saved attributes are not a JSON object")
    out: dict[str, Any] = {}
    pickled: set[str] = set()
    for key, item in entries.items():
        if isinstance(item, dict) and ":serialized:" in item:
            pickled.add(key)
            blob = base64.b64decode(str(item[":serialized:"]).encode())
            if trust_code:
                import cloudpickle

                out[key] = cloudpickle.loads(blob)
                continue
            try:
                out[key] = _SafeUnpickler(io.BytesIO(blob), key, str(p)).load()
            except PolicyFileError:
                raise
            except Exception as exc:  # a damaged pickle
                raise PolicyFileError(f"{p}: its saved {key!r} cannot be read ({exc.__class__.__name__}: {exc})") from exc
        else:
            out[key] = item
    return out, pickled


__all__ = ["PolicyFileError", "saved_data"]
