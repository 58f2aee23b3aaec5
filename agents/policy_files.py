"""Reading a Stable-Baselines3 model file without running code from it.

An SB3 `.zip` keeps the model's weights as tensors (read with `torch.load(weights_only=True)`)
and its other attributes as JSON, where what JSON cannot hold (the spaces, the policy
class, the learning-rate schedule, the replay buffer's class) is a base64 cloudpickle.
`SAC.load` unpickles those with `cloudpickle.loads`, which runs whatever a crafted file
names: a policy someone sent you could run any command as it loads. `saved_data` reads
them with an unpickler that hands out only named classes and functions such entries are
made of (gymnasium spaces, numpy arrays, scalars and generators, SB3's schedules and
train-frequency types, and, by their own class hierarchy, SB3's policies, buffers, noise
and feature extractors, torch activations and optimisers, each defined in the module
named), looks them up only in modules it imported itself (a file never makes it import
one: importing runs the module), refuses to set attributes on a class or function (which
would change it for the whole process) and refuses anything else, naming the entry and the
global. `load_agent` reads the file once and hands SB3 the same bytes with the result as
`custom_objects`, so SB3 unpickles nothing itself. A file that holds code (a lambda
schedule, a class defined in a script) loads only with `trust_code=True`.
"""

from __future__ import annotations

import base64
import io
import json
import os
import pickle
import zipfile
from pathlib import Path
from typing import Any


class PolicyFileError(ValueError):
    """A model file that cannot be read safely, or not at all."""


# Functions (not classes) that numpy's and copyreg's own pickles call to rebuild arrays,
# scalars, dtypes and random generators.
_FUNCTIONS = {
    ("numpy._core.multiarray", "_reconstruct"), ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "scalar"), ("numpy.core.multiarray", "scalar"),
    ("numpy._core.numeric", "_frombuffer"), ("numpy.core.numeric", "_frombuffer"),
    ("numpy.random._pickle", "__generator_ctor"), ("numpy.random._pickle", "__bit_generator_ctor"),
    ("numpy.random._pickle", "__randomstate_ctor"), ("numpy.random.bit_generator", "__pyx_unpickle_SeedSequence"),
    ("copyreg", "_reconstructor"),
}
# Classes by exact name. Only modules this list names are looked up, and only once they
# are loaded (`_allowed`): nothing is imported because a pickle names it, since importing
# a module runs it.
_CLASSES = {
    ("collections", "OrderedDict"), ("collections", "deque"),
    ("builtins", "set"), ("builtins", "frozenset"), ("builtins", "slice"), ("builtins", "complex"),
    ("builtins", "object"),
    ("numpy", "dtype"), ("numpy", "ndarray"),
    ("numpy.random._pcg64", "PCG64"), ("numpy.random._mt19937", "MT19937"), ("numpy.random._philox", "Philox"),
    ("numpy.random._sfc64", "SFC64"), ("numpy.random.bit_generator", "SeedSequence"),
    ("numpy.random._generator", "Generator"), ("numpy.random.mtrand", "RandomState"),
    ("gymnasium.spaces.box", "Box"), ("gymnasium.spaces.dict", "Dict"), ("gymnasium.spaces.discrete", "Discrete"),
    ("gymnasium.spaces.multi_discrete", "MultiDiscrete"), ("gymnasium.spaces.multi_binary", "MultiBinary"),
    ("gymnasium.spaces.tuple", "Tuple"),
    ("stable_baselines3.common.utils", "FloatSchedule"), ("stable_baselines3.common.utils", "ConstantSchedule"),
    ("stable_baselines3.common.utils", "LinearSchedule"),
    ("stable_baselines3.common.type_aliases", "TrainFreq"), ("stable_baselines3.common.type_aliases", "TrainFrequencyUnit"),
}
# Modules whose classes of these kinds (by their own __mro__, which a pickle cannot
# change: BUILD on a class is refused) are allowed: policies, buffers, noise, extractors,
# torch activations and optimisers. Each class must be defined in the module named.
_KIND_MODULES = (
    "stable_baselines3.common.policies", "stable_baselines3.common.buffers", "stable_baselines3.common.noise",
    "stable_baselines3.common.torch_layers", "stable_baselines3.sac.policies", "stable_baselines3.td3.policies",
    "stable_baselines3.ppo.policies", "stable_baselines3.a2c.policies", "stable_baselines3.dqn.policies",
    "stable_baselines3.ddpg.policies", "agents.features", "torch.nn.modules.activation",
)


def _kinds() -> tuple[type, ...]:
    import torch
    from stable_baselines3.common.buffers import BaseBuffer
    from stable_baselines3.common.noise import ActionNoise
    from stable_baselines3.common.policies import BasePolicy
    from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

    return (BasePolicy, BaseBuffer, ActionNoise, BaseFeaturesExtractor, torch.nn.Module, torch.optim.Optimizer)


def _loaded_modules() -> None:
    """Import what the allowlists name (fixed here, never taken from a file)."""
    import importlib

    for name in {m for m, _ in _CLASSES | _FUNCTIONS} | set(_KIND_MODULES) | {"numpy.dtypes"}:
        try:
            importlib.import_module(name)
        except ImportError:  # another numpy or SB3 layout: that entry is simply absent
            pass


def _allowed(module: str, name: str) -> Any:
    """The object a pickle names, if it is on the allowlists; None otherwise."""
    import sys

    mod = sys.modules.get(module)
    if mod is None or "." in name:
        return None
    obj = getattr(mod, name, None)
    if obj is None:
        return None
    if (module, name) in _FUNCTIONS:
        return obj
    if not isinstance(obj, type):
        return None
    if (module, name) in _CLASSES:
        return obj
    kinds = _kinds()
    own = getattr(obj, "__module__", None) == module
    if own and module in _KIND_MODULES and any(k in obj.__mro__ for k in kinds):
        return obj
    # torch's optimisers live one module each (torch.optim.adam.Adam).
    if own and module.startswith("torch.optim.") and _torch_optimizer(obj):
        return obj
    import numpy as np

    # numpy's scalar types (numpy.float32) and dtype classes (numpy.dtypes.Float32DType).
    if (module == "numpy" and np.generic in obj.__mro__) or (module == "numpy.dtypes" and np.dtype in obj.__mro__):
        return obj
    return None


def _torch_optimizer(obj: type) -> bool:
    import torch

    return torch.optim.Optimizer in obj.__mro__


class _SafeUnpickler(pickle._Unpickler):  # type: ignore[name-defined,misc]
    """The pure-Python unpickler (its BUILD step can be refused on classes, which the C
    one cannot) with `find_class` limited to the allowlists."""

    dispatch = dict(pickle._Unpickler.dispatch)  # type: ignore[attr-defined]

    def __init__(self, file: io.BytesIO, key: str, where: str) -> None:
        super().__init__(file)
        self.key, self.where = key, where
        self._named: set[int] = set()  # what find_class handed out: classes and functions, never to be changed

    def _refuse(self, what: str, why: str = "which loading would import and run") -> PolicyFileError:
        return PolicyFileError(
            f"{self.where}: its saved {self.key!r} {what}, {why}; an SB3 model "
            "file holds only spaces, arrays, schedules and policy, buffer and noise classes. Load it with "
            "load_agent(..., trust_code=True) (eval-agent --trust-code) only if you trust whoever made it")

    def find_class(self, module: str, name: str) -> Any:
        obj = _allowed(module, name)
        if obj is None:
            raise self._refuse(f"names {module}.{name}")
        self._named.add(id(obj))
        return obj

    def persistent_load(self, pid: Any) -> Any:
        raise self._refuse(f"names a persistent object {pid!r}")

    def _load_build(self) -> None:
        # BUILD sets attributes on the object below its state; on a class or function
        # that would change it for the whole process (its methods, its subclass hooks).
        target = self.stack[-2]
        if isinstance(target, type) or id(target) in self._named:
            raise self._refuse(f"sets attributes on {getattr(target, '__qualname__', type(target).__name__)}",
                               "which would change it for the whole process")
        pickle._Unpickler.load_build(self)  # type: ignore[attr-defined]

    dispatch[pickle.BUILD[0]] = _load_build


def saved_data(file: str | os.PathLike[str] | bytes, trust_code: bool = False,
               where: str | None = None) -> tuple[dict[str, Any], set[str]]:
    """The attributes saved in an SB3 model `.zip` (a path, or its bytes: read it once and
    hand SB3 the same bytes) and the names of those that were pickled, each unpickled
    without importing or calling anything but what such entries are made of
    (`trust_code`: with cloudpickle, as SB3 itself does). `where` names the file in errors."""
    if isinstance(file, bytes):
        src: Any = io.BytesIO(file)
        where = where or "the model file"
    else:
        src = Path(file)
        where = where or str(src)
    try:
        with zipfile.ZipFile(src) as z:
            raw = z.read("data").decode()
    except (zipfile.BadZipFile, KeyError, OSError, UnicodeDecodeError) as exc:
        raise PolicyFileError(f"{where} is not a readable SB3 model file ({exc.__class__.__name__}: {exc})") from exc
    try:
        entries = json.loads(raw)
    except json.JSONDecodeError as exc:
        raise PolicyFileError(f"{where}: its saved attributes are not JSON ({exc})") from exc
    if not isinstance(entries, dict):
        raise PolicyFileError(f"{where}: its saved attributes are not a JSON object")
    if not trust_code:
        _loaded_modules()
    out: dict[str, Any] = {}
    pickled: set[str] = set()
    for key, item in entries.items():
        if not (isinstance(item, dict) and ":serialized:" in item):
            out[key] = item
            continue
        pickled.add(key)
        try:
            blob = base64.b64decode(str(item[":serialized:"]).encode(), validate=True)
            if trust_code:
                import cloudpickle

                out[key] = cloudpickle.loads(blob)
            else:
                out[key] = _SafeUnpickler(io.BytesIO(blob), key, where).load()
        except PolicyFileError:
            raise
        except Exception as exc:  # a damaged entry
            raise PolicyFileError(f"{where}: its saved {key!r} cannot be read ({exc.__class__.__name__}: {exc})") from exc
    return out, pickled


__all__ = ["PolicyFileError", "saved_data"]
