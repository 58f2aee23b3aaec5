"""Reading a Stable-Baselines3 model file without running anything from it.

An SB3 `.zip` keeps the model's weights as tensors and its other attributes as JSON,
where what JSON cannot hold (the spaces, the policy class, schedules, the train
frequency, the replay buffer's class) is a base64 cloudpickle. `SAC.load` unpickles those
with `cloudpickle.loads`, which runs whatever a crafted file names: a policy someone sent
you could run any command as it loads. Restricting what an unpickler may call is not
enough (numpy's own array and dtype reconstruction, called with crafted arguments,
corrupts memory), so nothing here is unpickled at all:

- `parse` reads a pickle's opcodes (`pickletools.genops`, which executes nothing) into
  inert nodes: plain values, `Ref(module, name)` for a global, `Call` for what a REDUCE or
  NEWOBJ would have called, with the state a BUILD would have set.
- `decode` turns the nodes of the few shapes SB3 writes into fresh objects made by this
  module's own calls with checked plain arguments: gymnasium spaces, numeric numpy arrays
  and dtypes, SB3's schedules, train frequency and action noise, and classes by exact
  name (SB3's policies and buffers, this package's feature extractors, torch activations
  and optimisers). Anything else is refused, naming the entry.
- `checked_zip` also refuses tensor files and variable names other than the algorithm's
  own (SB3's loader sets attributes by the names it finds in them).

What a loaded model does not need to act is not read: the last observations, the episode
buffers and the learning-rate schedule SB3 remakes from the learning rate. A file that
holds code (a lambda schedule, a class defined in a script) loads only with
`load_agent(path, trust_code=True)`, which lets SB3 unpickle it as it normally does.

A training checkpoint's replay buffer is kept as arrays (`save_replay_buffer`,
`load_replay_buffer`), not as SB3's pickled buffer object, so that resuming a run folder
runs nothing from it either.
"""

from __future__ import annotations

import base64
import io
import json
import pickletools
import zipfile
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any


class PolicyFileError(ValueError):
    """A model file that cannot be read safely, or not at all."""


@dataclass(frozen=True)
class Ref:
    """A global a pickle names (never imported by `parse`)."""

    module: str
    name: str

    def __str__(self) -> str:
        return f"{self.module}.{self.name}"


@dataclass(eq=False)
class Call:
    """What a REDUCE or NEWOBJ would have done: `func(*args)`, then BUILD's `state`,
    SETITEMS' `items` and APPENDS' `elements`."""

    func: Any
    args: Any
    state: Any = None
    items: list[tuple[Any, Any]] = field(default_factory=list)
    elements: list[Any] = field(default_factory=list)


_CONSTANTS = {"INT", "BININT", "BININT1", "BININT2", "LONG", "LONG1", "LONG4", "FLOAT", "BINFLOAT", "UNICODE",
              "BINUNICODE", "SHORT_BINUNICODE", "BINUNICODE8", "BINBYTES", "SHORT_BINBYTES", "BINBYTES8",
              "BINSTRING", "SHORT_BINSTRING", "STRING"}


def parse(blob: bytes, what: str = "the pickle") -> Any:
    """The value a pickle describes, as inert nodes (`Ref`, `Call`) and plain values;
    nothing is imported, called or constructed but lists, dicts, tuples and sets."""
    stack: list[Any] = []
    marks: list[list[Any]] = []
    memo: dict[int, Any] = {}

    def pop_mark() -> list[Any]:
        nonlocal stack
        items, stack = stack, marks.pop()
        return items

    def refuse(why: str) -> PolicyFileError:
        return PolicyFileError(f"{what}: {why}")

    if len(blob) > MAX_ENTRY_BYTES:
        raise refuse(f"{len(blob)} bytes, more than the {MAX_ENTRY_BYTES} an SB3 attribute takes")
    count = 0
    for op, arg, _ in pickletools.genops(blob):
        count += 1
        if count > MAX_OPCODES:
            raise refuse(f"more than {MAX_OPCODES} pickle opcodes")
        name = op.name
        if name in ("PROTO", "FRAME"):
            continue
        if name == "STOP":
            if len(stack) != 1 or marks:
                raise refuse("a malformed pickle")
            return stack[0]
        if name in _CONSTANTS:
            stack.append(arg)
        elif name == "NONE":
            stack.append(None)
        elif name in ("NEWTRUE", "NEWFALSE"):
            stack.append(name == "NEWTRUE")
        elif name == "BYTEARRAY8":
            stack.append(bytes(arg))
        elif name == "MARK":
            marks.append(stack)
            stack = []
        elif name == "EMPTY_DICT":
            stack.append({})
        elif name == "EMPTY_LIST":
            stack.append([])
        elif name == "EMPTY_TUPLE":
            stack.append(())
        elif name == "EMPTY_SET":
            stack.append(set())
        elif name == "TUPLE":  # pop_mark() first: it rebinds `stack`
            items = pop_mark()
            stack.append(tuple(items))
        elif name in ("TUPLE1", "TUPLE2", "TUPLE3"):
            n = int(name[-1])
            if len(stack) < n:
                raise refuse("a malformed pickle")
            items = stack[-n:]
            del stack[-n:]
            stack.append(tuple(items))
        elif name == "LIST":
            items = pop_mark()
            stack.append(items)
        elif name == "DICT":
            items = pop_mark()
            stack.append(_pairs(items, refuse))
        elif name == "FROZENSET":
            items = pop_mark()
            stack.append(frozenset(_hashable(v, refuse) for v in items))
        elif name in ("SETITEM", "SETITEMS"):
            items = [stack.pop(), stack.pop()][::-1] if name == "SETITEM" else pop_mark()
            target = stack[-1]
            pairs = list(zip(items[::2], items[1::2]))
            if isinstance(target, dict):
                target.update((_hashable(k, refuse), v) for k, v in pairs)
            elif isinstance(target, Call):
                target.items.extend(pairs)
            else:
                raise refuse("sets items on something that is not a dict")
        elif name in ("APPEND", "APPENDS", "ADDITEMS"):
            items = [stack.pop()] if name == "APPEND" else pop_mark()
            target = stack[-1]
            if isinstance(target, list) and name != "ADDITEMS":
                target.extend(items)
            elif isinstance(target, set) and name == "ADDITEMS":
                target.update(_hashable(v, refuse) for v in items)
            elif isinstance(target, Call):
                target.elements.extend(items)
            else:
                raise refuse("appends to something that is not a list")
        elif name == "GLOBAL":
            module, _, qual = str(arg).partition(" ")
            stack.append(Ref(module, qual))
        elif name == "STACK_GLOBAL":
            qual, module = stack.pop(), stack.pop()
            if not (isinstance(module, str) and isinstance(qual, str)):
                raise refuse("a malformed global")
            stack.append(Ref(module, qual))
        elif name in ("REDUCE", "NEWOBJ"):
            args, func = stack.pop(), stack.pop()
            if not isinstance(args, tuple):
                raise refuse(f"{name} with arguments that are not a tuple")
            stack.append(Call(func, args))
        elif name == "NEWOBJ_EX":
            kwargs, args, func = stack.pop(), stack.pop(), stack.pop()
            if not (isinstance(args, tuple) and isinstance(kwargs, dict) and not kwargs):
                raise refuse("NEWOBJ_EX with keyword arguments")
            stack.append(Call(func, args))
        elif name == "BUILD":
            state = stack.pop()
            target = stack[-1]
            if not isinstance(target, Call) or target.state is not None:
                raise refuse("sets the state of something it did not construct")
            target.state = state
        elif name in ("MEMOIZE",):
            memo[len(memo)] = stack[-1]
        elif name in ("PUT", "BINPUT", "LONG_BINPUT"):
            memo[int(arg)] = stack[-1]
        elif name in ("GET", "BINGET", "LONG_BINGET"):
            if int(arg) not in memo:
                raise refuse("a malformed pickle")
            stack.append(memo[int(arg)])
        elif name == "POP":
            stack.pop()
        elif name == "POP_MARK":
            pop_mark()
        elif name == "DUP":
            stack.append(stack[-1])
        else:  # INST, OBJ, PERSID, BINPERSID, EXT1-4, NEXT_BUFFER, READONLY_BUFFER
            raise refuse(f"uses the {name} opcode, which SB3's files do not")
    raise refuse("a pickle without its end")


def _hashable(v: Any, refuse: Any) -> Any:
    # Scalars only: hashing a deeply nested or self-doubling tuple recurses in C.
    if not isinstance(v, (str, int, float, bool, bytes, type(None))):
        raise refuse("a dict key or set item that is not a plain value")
    return v


def _pairs(items: list[Any], refuse: Any) -> dict[Any, Any]:
    return {_hashable(k, refuse): v for k, v in zip(items[::2], items[1::2])}


# --- decoding: SB3's shapes into objects made here -------------------------------------

# Limits far above what SB3 writes, so that a tiny file cannot make this reader (or SB3,
# which builds the networks the spaces imply) run out of memory or time.
MAX_DATA_BYTES = 16 * 2**20  # the zip's "data" JSON
MAX_ENTRY_BYTES = 2**20  # one pickled attribute
MAX_OPCODES = 200_000
MAX_NODES = 100_000  # values the decoder visits, counting shared ones each time
MAX_SPACE_SIZE = 10_000_000  # elements of a Box, categories of a Discrete, bits of a MultiBinary

_NUMERIC = {"b1", "i1", "i2", "i4", "i8", "u1", "u2", "u4", "u8", "f2", "f4", "f8"}
_DTYPE_KINDS = {"?": "b1"}


class _Decoder:
    def __init__(self, key: str, where: str) -> None:
        self.key, self.where = key, where
        self.visits = 0

    def visit(self) -> None:
        self.visits += 1
        if self.visits > MAX_NODES:
            raise self.refuse(f"expands to more than {MAX_NODES} values")

    def refuse(self, what: str) -> PolicyFileError:
        return PolicyFileError(
            f"{self.where}: its saved {self.key!r} {what}; SB3's own loader would unpickle it, running what it "
            "names. Load it with load_agent(..., trust_code=True) (eval-agent --trust-code) only if you trust "
            "whoever made it")

    # classes by exact name
    def cls(self, node: Any) -> type:
        if not isinstance(node, Ref):
            raise self.refuse(f"holds {type(node).__name__} where a class belongs")
        obj = _allowed_class(node)
        if obj is None:
            raise self.refuse(f"names {node}")
        return obj

    def dtype(self, node: Any) -> Any:
        import numpy as np

        if not (isinstance(node, Call) and node.func == Ref("numpy", "dtype") and len(node.args) == 3
                and isinstance(node.args[0], str)):
            raise self.refuse("holds a dtype of an unknown form")
        code = _DTYPE_KINDS.get(node.args[0], node.args[0])
        if code not in _NUMERIC:
            raise self.refuse(f"holds a numpy dtype {node.args[0]!r}, not a plain number type")
        dt = np.dtype(code)
        state = node.state
        if state is not None:
            if not (isinstance(state, tuple) and len(state) >= 2 and state[1] in ("<", ">", "|", "=")
                    and all(s is None for s in state[2:5])):
                raise self.refuse("holds a structured or object dtype")
            if state[1] in ("<", ">") and dt.itemsize > 1:
                dt = dt.newbyteorder(state[1])
        return dt

    def array(self, node: Any) -> Any:
        if not isinstance(node, Call) or not isinstance(node.func, Ref):
            raise self.refuse("holds an array of an unknown form")
        f = node.func
        if f.name == "_frombuffer" and f.module in ("numpy._core.numeric", "numpy.core.numeric") and len(node.args) == 4:
            buf, dt, shape, order = node.args
            return self._from_bytes(buf, self.dtype(dt), shape, order)
        if f.name == "_reconstruct" and f.module in ("numpy._core.multiarray", "numpy.core.multiarray"):
            st = node.state
            if not (isinstance(st, tuple) and len(st) == 5):
                raise self.refuse("holds an array of an unknown form")
            _, shape, dt, fortran, raw = st
            return self._from_bytes(raw, self.dtype(dt), shape, "F" if fortran else "C")
        if f.name == "scalar" and f.module in ("numpy._core.multiarray", "numpy.core.multiarray") and len(node.args) == 2:
            dt = self.dtype(node.args[0])
            return self._from_bytes(node.args[1], dt, (), "C")[()]
        raise self.refuse(f"names {f}")

    def _from_bytes(self, buf: Any, dt: Any, shape: Any, order: Any) -> Any:
        import numpy as np

        if not (isinstance(buf, (bytes, bytearray)) and isinstance(shape, tuple)
                and all(isinstance(s, int) and s >= 0 for s in shape) and order in ("C", "F")):
            raise self.refuse("holds an array of an unknown form")
        if len(shape) > 32 or any(s > MAX_SPACE_SIZE for s in shape):
            raise self.refuse(f"holds an array of shape {shape[:8]}, larger than any SB3 writes")
        n = int(np.prod(shape, dtype=np.int64)) if shape else 1
        if n * dt.itemsize != len(buf):
            raise self.refuse(f"holds an array whose {len(buf)} bytes are not its shape {shape} of {dt}")
        return np.frombuffer(bytes(buf), dtype=dt).reshape(shape, order=order).copy()

    def number_or_array(self, node: Any) -> Any:
        if isinstance(node, (int, float)) and not isinstance(node, bool):
            return node
        return self.array(node)

    def _class_of(self, node: Any) -> Ref | None:
        """The class a constructed object's node makes: NEWOBJ(cls, ()) or
        copyreg.__reduce_ex__'s _reconstructor(cls, object, None)."""
        if not isinstance(node, Call):
            return None
        if isinstance(node.func, Ref) and node.func == Ref("copyreg", "_reconstructor"):
            if len(node.args) == 3 and isinstance(node.args[0], Ref) and node.args[1] == Ref("builtins", "object"):
                return node.args[0]
            return None
        return node.func if isinstance(node.func, Ref) else None

    def space(self, node: Any) -> Any:
        from gymnasium import spaces

        self.visit()
        ref = self._class_of(node)
        st = node.state if isinstance(node, Call) else None
        if ref is None or not isinstance(st, dict):
            raise self.refuse("holds a space of an unknown form")
        name = (ref.module, ref.name)
        if name == ("gymnasium.spaces.box", "Box"):
            dt = self.dtype(st["dtype"]) if isinstance(st.get("dtype"), Call) else None
            low, high = self.array(st["low"]), self.array(st["high"])
            self._size(low.size)
            return spaces.Box(low=low, high=high, shape=tuple(low.shape), dtype=dt if dt is not None else low.dtype)
        if name == ("gymnasium.spaces.dict", "Dict"):
            sub = st.get("spaces")
            pairs = self._mapping(sub)
            return spaces.Dict(OrderedDict((str(k), self.space(v)) for k, v in pairs))
        if name == ("gymnasium.spaces.discrete", "Discrete"):
            n = int(self.number_or_array(st["n"]))
            self._size(n)
            return spaces.Discrete(n, start=int(self.number_or_array(st.get("start", 0))))
        if name == ("gymnasium.spaces.multi_discrete", "MultiDiscrete"):
            nvec = self.array(st["nvec"])
            self._size(int(nvec.max(initial=0)))
            start = st.get("start")
            return spaces.MultiDiscrete(nvec, start=None if start is None else self.array(start))
        if name == ("gymnasium.spaces.multi_binary", "MultiBinary"):
            import numpy as np

            n = st["n"]
            if isinstance(n, int) and not isinstance(n, bool):
                dims = [n]
            elif isinstance(n, (list, tuple)):
                dims = [int(v) for v in n]
            else:
                dims = [int(v) for v in np.atleast_1d(self.array(n))]
            big = [d for d in dims if not 0 <= d <= MAX_SPACE_SIZE]
            self._size(big[0] if big else int(np.prod(dims, dtype=np.int64)))
            return spaces.MultiBinary(n if isinstance(n, int) else dims)
        if name == ("gymnasium.spaces.tuple", "Tuple"):
            return spaces.Tuple([self.space(v) for v in st["spaces"]])
        raise self.refuse(f"names {ref}")

    def _size(self, n: int) -> None:
        if not 0 <= n <= MAX_SPACE_SIZE:
            raise self.refuse(f"holds a space of size {n}, beyond the {MAX_SPACE_SIZE} this reader takes")

    def _mapping(self, node: Any) -> list[tuple[Any, Any]]:
        if isinstance(node, dict):
            return list(node.items())
        if isinstance(node, Call) and node.func == Ref("collections", "OrderedDict"):
            pairs = list(node.items)
            for arg in node.args:  # OrderedDict([(k, v), ...])
                if not isinstance(arg, list) or not all(isinstance(p, (list, tuple)) and len(p) == 2 for p in arg):
                    raise self.refuse("holds a mapping of an unknown form")
                pairs.extend((p[0], p[1]) for p in arg)
            return pairs
        raise self.refuse("holds a mapping of an unknown form")

    def schedule(self, node: Any) -> Any:
        from stable_baselines3.common import utils

        if isinstance(node, (int, float)) and not isinstance(node, bool):
            return float(node)
        ref = self._class_of(node)
        st = node.state if isinstance(node, Call) else None
        if ref is None or ref.module != "stable_baselines3.common.utils" or not isinstance(st, dict):
            raise self.refuse("holds a schedule of an unknown form (a schedule written as a function is code)")

        def num(k: str) -> float:
            v = st.get(k)
            if not isinstance(v, (int, float)) or isinstance(v, bool):
                raise self.refuse(f"holds a {ref.name} whose {k} is not a number")
            return float(v)

        if ref.name == "LinearSchedule":
            return utils.LinearSchedule(num("start"), num("end"), num("end_fraction"))
        if ref.name == "ConstantSchedule":
            return utils.ConstantSchedule(num("val"))
        if ref.name == "FloatSchedule":
            return utils.FloatSchedule(self.schedule(st.get("value_schedule")))
        raise self.refuse(f"names {ref}")

    def train_freq(self, node: Any) -> Any:
        from stable_baselines3.common.type_aliases import TrainFreq, TrainFrequencyUnit

        if isinstance(node, Call) and node.func == Ref("stable_baselines3.common.type_aliases", "TrainFreq") \
                and len(node.args) == 2 and isinstance(node.args[0], int):
            unit = node.args[1]
            cls = Ref("stable_baselines3.common.type_aliases", "TrainFrequencyUnit")
            if isinstance(unit, Call) and unit.func == cls and len(unit.args) == 1 and unit.args[0] in ("step", "episode"):
                return TrainFreq(node.args[0], TrainFrequencyUnit(unit.args[0]))
            # Some Pythons (3.11.2) pickle an enum member as getattr(its class, its name).
            if isinstance(unit, Call) and unit.func == Ref("builtins", "getattr") and len(unit.args) == 2 \
                    and unit.args[0] == cls and unit.args[1] in ("STEP", "EPISODE"):
                return TrainFreq(node.args[0], TrainFrequencyUnit[unit.args[1]])
        raise self.refuse("holds a train frequency of an unknown form")

    def policy_kwargs(self, node: Any) -> dict[str, Any]:
        if not isinstance(node, dict):
            raise self.refuse("holds policy keywords that are not a dict")
        return {str(k): self.plain_or_class(v) for k, v in node.items()}

    def plain_or_class(self, node: Any) -> Any:
        self.visit()
        if isinstance(node, Call) and isinstance(node.func, Ref) and node.func.name == "scalar":
            return self.array(node)  # a numpy scalar (log_std_init=np.float32(-1))
        if isinstance(node, Ref):
            return self.cls(node)
        if isinstance(node, (str, int, float, bool, type(None), bytes)):
            return node
        if isinstance(node, list):
            return [self.plain_or_class(v) for v in node]
        if isinstance(node, tuple):
            return tuple(self.plain_or_class(v) for v in node)
        if isinstance(node, dict):
            return {k: self.plain_or_class(v) for k, v in node.items()}
        raise self.refuse("holds a value that is not plain data or a class")


def _allowed_class(ref: Ref) -> type | None:
    """The class `ref` names if it is one SB3 stores by reference: a policy or buffer of
    SB3's, a feature extractor of SB3's or this package's, a torch activation or
    optimiser; defined in the module named. Only those modules are imported."""
    import importlib

    import torch
    from stable_baselines3.common.buffers import BaseBuffer
    from stable_baselines3.common.policies import BasePolicy
    from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

    kinds = {
        "stable_baselines3.common.policies": (BasePolicy,), "stable_baselines3.sac.policies": (BasePolicy,),
        "stable_baselines3.td3.policies": (BasePolicy,), "stable_baselines3.ppo.policies": (BasePolicy,),
        "stable_baselines3.a2c.policies": (BasePolicy,), "stable_baselines3.dqn.policies": (BasePolicy,),
        "stable_baselines3.ddpg.policies": (BasePolicy,), "stable_baselines3.common.buffers": (BaseBuffer,),
        "stable_baselines3.her.her_replay_buffer": (BaseBuffer,),
        "stable_baselines3.common.torch_layers": (BaseFeaturesExtractor,), "agents.features": (BaseFeaturesExtractor,),
        "torch.nn.modules.activation": (torch.nn.Module,), "torch.nn.modules.linear": (torch.nn.Module,),
        "stable_baselines3.common.sb2_compat.rmsprop_tf_like": (torch.optim.Optimizer,),
    }
    import sys

    # torch's optimisers live one module each (torch.optim.adam.Adam), loaded with torch.
    optim = ref.module.startswith("torch.optim.") and ref.module.count(".") == 2 and ref.module in sys.modules
    if ref.module not in kinds and not optim:
        return None
    if "." in ref.name or ref.name.startswith("_"):
        return None
    try:
        obj = getattr(importlib.import_module(ref.module), ref.name, None)
    except ImportError:
        return None
    bases = (torch.optim.Optimizer,) if optim else kinds[ref.module]
    if isinstance(obj, type) and obj.__module__ == ref.module and any(b in obj.__mro__ for b in bases):
        return obj
    return None


# Attributes SB3 pickles, and how each is read. What acting does not need is not read:
# SB3 remakes lr_schedule from learning_rate, and the last observations, episode buffers
# and exploration noise matter only to a learn() that continues the same run (pass
# action_noise= again for that).
_NOT_READ = {"lr_schedule": None, "action_noise": None, "_last_obs": None, "_last_original_obs": None, "_last_episode_starts": None,
             "ep_info_buffer": None, "ep_success_buffer": None}


def _decode(key: str, node: Any, d: _Decoder) -> Any:
    if key in ("observation_space", "action_space"):
        return d.space(node)
    if key in ("policy_class", "replay_buffer_class", "rollout_buffer_class"):
        return d.cls(node)
    if key in ("learning_rate", "clip_range", "clip_range_vf", "exploration_schedule"):
        return d.schedule(node)
    if key == "train_freq":
        return d.train_freq(node)
    if key in ("policy_kwargs", "replay_buffer_kwargs", "rollout_buffer_kwargs"):
        return d.policy_kwargs(node)
    raise d.refuse("is a pickled attribute SB3's SAC, TD3, PPO, A2C and DQN do not save")


# Tensor files and variables SB3 saves for each algorithm (`_get_torch_save_params`):
# SB3's loader sets attributes by the names it finds, so no other name is let through.
_TORCH_FILES = {
    "sac": ({"policy", "actor.optimizer", "critic.optimizer", "ent_coef_optimizer"}, {"log_ent_coef", "ent_coef_tensor"}),
    "td3": ({"policy", "actor.optimizer", "critic.optimizer"}, set()),
    "ppo": ({"policy", "policy.optimizer"}, set()),
    "a2c": ({"policy", "policy.optimizer"}, set()),
    "dqn": ({"policy", "policy.optimizer"}, set()),
}
_OTHER_FILES = {"data", "pytorch_variables.pth", "_stable_baselines3_version", "system_info.txt"}


# Attributes SB3 never saves (`_excluded_save_params` of its algorithms): as plain JSON in
# a file they would replace the live objects SB3's loader builds (`env` would even make
# an environment from an id that names any module).
_NEVER_SAVED = {"env", "policy", "device", "replay_buffer", "rollout_buffer", "_vec_normalize_env", "_logger",
                "_custom_logger", "actor", "critic", "critic_target", "actor_target", "q_net", "q_net_target"}
_PLAIN_LIMITS = {"buffer_size": 10_000_000, "batch_size": 1_000_000, "n_steps": 10_000_000, "n_envs": 10_000}


def checked_zip(blob: bytes, algo: str, where: str, trust_code: bool = False) -> dict[str, Any]:
    """SB3 `custom_objects` for a model file's bytes (`blob`, as read once: SB3 is then
    handed the same bytes): every pickled attribute decoded by `decode` or left out, after
    checking that its tensor files and variables are the algorithm's own and its plain
    attributes plain values of attributes SB3 saves. `trust_code`: {} (SB3 unpickles the
    file itself). Any problem is a PolicyFileError naming the file."""
    try:
        return _checked_zip(blob, algo, where, trust_code)
    except PolicyFileError:
        raise
    except Exception as exc:  # anything else a damaged or crafted file provokes (zlib, recursion, memory)
        raise PolicyFileError(f"{where} is not a readable SB3 model file ({exc.__class__.__name__}: {exc})") from exc


def _checked_zip(blob: bytes, algo: str, where: str, trust_code: bool) -> dict[str, Any]:
    import torch

    try:
        z = zipfile.ZipFile(io.BytesIO(blob))
        names = set(z.namelist())
        size = z.getinfo("data").file_size
        if size > MAX_DATA_BYTES:
            raise PolicyFileError(f"{where}: its saved attributes take {size} bytes, more than the {MAX_DATA_BYTES} "
                                  "SB3 writes")
        raw = z.read("data").decode()
    except PolicyFileError:
        raise
    except (zipfile.BadZipFile, KeyError, OSError, UnicodeDecodeError) as exc:
        raise PolicyFileError(f"{where} is not a readable SB3 model file ({exc.__class__.__name__}: {exc})") from exc
    if trust_code:
        return {}
    files, variables = _TORCH_FILES.get(algo, (set(), set()))
    extra = sorted(n for n in names - _OTHER_FILES if not (n.endswith(".pth") and n[:-4] in files))
    if extra:
        raise PolicyFileError(f"{where} holds {extra}, which an SB3 {algo.upper()} file does not "
                              f"(expected {sorted(f + '.pth' for f in files)} and {sorted(_OTHER_FILES)})")
    if "pytorch_variables.pth" in names:
        try:
            found = torch.load(io.BytesIO(z.read("pytorch_variables.pth")), map_location="cpu", weights_only=True)
        except Exception as exc:
            raise PolicyFileError(f"{where}: its pytorch_variables.pth cannot be read ({exc.__class__.__name__})") from exc
        if not isinstance(found, dict) or not set(found) <= variables:
            said = sorted(map(str, found)) if isinstance(found, dict) else type(found).__name__
            raise PolicyFileError(f"{where}: its pytorch_variables.pth holds {said}, not {algo.upper()}'s own "
                                  f"variables {sorted(variables)}")
    try:
        entries = json.loads(raw)
    except (json.JSONDecodeError, RecursionError) as exc:
        raise PolicyFileError(f"{where}: its saved attributes are not JSON SB3 writes ({exc.__class__.__name__})") from exc
    if not isinstance(entries, dict):
        raise PolicyFileError(f"{where}: its saved attributes are not a JSON object")
    algo_cls = _sb3_class(algo)
    custom: dict[str, Any] = {}
    for key, item in entries.items():
        serialized = isinstance(item, dict) and ":serialized:" in item
        if key in _NEVER_SAVED and not (serialized and key in _NOT_READ):
            raise PolicyFileError(f"{where}: its saved attributes set {key!r}, which SB3 never saves: it would "
                                  "replace what SB3's loader builds")
        if not serialized:
            _check_plain(key, item, algo_cls, where)
            if key == "policy_kwargs":  # as saved: for load_agent's legacy-extractor check
                custom[key] = item
            continue
        if key in _NOT_READ:
            custom[key] = _NOT_READ[key]
            continue
        d = _Decoder(key, where)
        try:
            blob_k = base64.b64decode(str(item[":serialized:"]).encode(), validate=True)
        except Exception as exc:
            raise PolicyFileError(f"{where}: its saved {key!r} is not base64 ({exc})") from exc
        try:
            node = parse(blob_k, f"{where}: its saved {key!r}")
            custom[key] = _decode(key, node, d)
        except PolicyFileError:
            raise
        except Exception as exc:  # a malformed pickle, a missing field, a wrong type: not SB3's shape
            raise d.refuse(f"has an unexpected form ({exc.__class__.__name__}: {exc})") from exc
    return custom


def _sb3_class(algo: str) -> type | None:
    import stable_baselines3 as sb3

    return {"sac": sb3.SAC, "td3": sb3.TD3, "ppo": sb3.PPO, "a2c": sb3.A2C, "dqn": sb3.DQN}.get(algo)


def _check_plain(key: str, value: Any, algo_cls: type | None, where: str) -> None:
    """A plain JSON attribute must not shadow a method or property of the algorithm
    (SB3's loader sets every saved key on the model) and must be within sane sizes."""
    attr = getattr(algo_cls, key, None) if algo_cls is not None else None
    if attr is not None and (callable(attr) or isinstance(attr, property)):
        raise PolicyFileError(f"{where}: its saved attributes set {key!r}, a method of {algo_cls.__name__}")
    if key.startswith("__"):
        raise PolicyFileError(f"{where}: its saved attributes set {key!r}")
    limit = _PLAIN_LIMITS.get(key)
    if limit is not None and not (isinstance(value, int) and not isinstance(value, bool) and 0 < value <= limit):
        raise PolicyFileError(f"{where}: its saved {key} is {value!r}; this reader takes integers in 1-{limit}")


def rewrite_model_file(src: Any, out: Any, attributes: dict[str, Any] | None = None,
                       pickled: dict[str, bytes] | None = None, members: dict[str, bytes] | None = None) -> Any:
    """A copy of the SB3 model file `src` at `out` (with its metadata JSON beside it, if
    any) whose saved `attributes` (plain JSON values), `pickled` attributes (pickle
    bytes, stored as SB3 stores them) and zip `members` are replaced: the crafted files
    the tests and benchmarks/bad_inputs.py feed the readers."""
    import shutil
    from pathlib import Path

    src, out = Path(src), Path(out)
    entries_new = dict(attributes or {})
    entries_new.update({k: {":type:": "<class 'object'>", ":serialized:": base64.b64encode(b).decode()}
                        for k, b in (pickled or {}).items()})
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(out, "w") as zout:
        for item in zin.infolist():
            data = zin.read(item.filename)
            if item.filename == "data" and entries_new:
                data = json.dumps({**json.loads(data), **entries_new}).encode()
            data = (members or {}).get(item.filename, data)
            zout.writestr(item, data)
    if src.with_suffix(".json").is_file():
        shutil.copy(src.with_suffix(".json"), out.with_suffix(".json"))
    return out


def saved_attributes(path: Any, algo: str, trust_code: bool = False) -> dict[str, Any]:
    """`checked_zip` on the file at `path`."""
    from pathlib import Path

    p = Path(path)
    return checked_zip(p.read_bytes(), algo, str(p), trust_code=trust_code)


__all__ = ["Call", "PolicyFileError", "Ref", "check_buffer_kind", "checked_zip", "load_replay_buffer", "parse",
           "rewrite_model_file", "save_replay_buffer", "saved_attributes"]


# ---------------------------------------------------------------------- replay buffers
# SB3's `save_replay_buffer` pickles the whole buffer object, and `load_replay_buffer`
# unpickles it: a run folder someone sent you would run code as it resumes. A
# checkpoint's buffer is kept instead as its arrays alone in an .npz (read with
# allow_pickle=False) and poured into the fresh buffer the resumed model builds from its
# own spaces, which must match them entry for entry.

_BUFFER_ARRAYS = ("actions", "rewards", "dones", "timeouts")


def _buffer_arrays(buffer: Any) -> dict[str, Any]:
    """The arrays of an SB3 ReplayBuffer or DictReplayBuffer, by name (a Dict
    observation's entries as `observations/<key>`); next_observations is absent where
    `optimize_memory_usage` keeps none."""
    arrays: dict[str, Any] = {}
    for part in ("observations", "next_observations"):
        value = getattr(buffer, part, None)
        if isinstance(value, dict):
            arrays.update({f"{part}/{k}": v for k, v in value.items()})
        elif value is not None:
            arrays[part] = value
    arrays.update({k: getattr(buffer, k) for k in _BUFFER_ARRAYS})
    return arrays


_BUFFER_KINDS = ("ReplayBuffer", "DictReplayBuffer")
_BUFFER_META = {"pos": "i", "full": "b", "buffer_size": "i", "kind": "U", "optimize_memory_usage": "b"}


def check_buffer_kind(buffer: Any, where: str) -> None:
    """Refuse a replay buffer `save_replay_buffer` cannot keep (HER's, a custom class),
    before training time is spent on a run that could not be checkpointed."""
    kind = type(buffer).__name__
    if kind not in _BUFFER_KINDS:
        raise ValueError(f"{where}: checkpoints keep SB3's {' and '.join(_BUFFER_KINDS)} as arrays, not a {kind} "
                         "(replay_buffer_class)")


def _rows(name: str, pos: int, full: bool, size: int, optimize: bool) -> int:
    """Filled rows of buffer entry `name`: all when full, else up to `pos`, and one more
    for `observations` where `optimize_memory_usage` keeps the last transition's next
    observation there (SB3's ReplayBuffer.add writes it to row pos + 1)."""
    if full:
        return size
    return min(pos + 1, size) if optimize and name == "observations" else pos


def save_replay_buffer(buffer: Any, path: Any) -> Any:
    """An SB3 replay buffer's filled rows and position, atomically, as an .npz of
    arrays (nothing pickled), written straight to its temporary file;
    `load_replay_buffer` restores them."""
    import numpy as np

    from perception.files import atomic_file

    check_buffer_kind(buffer, str(path))
    optimize = bool(getattr(buffer, "optimize_memory_usage", False))
    rows = {name: a[:_rows(name, buffer.pos, buffer.full, buffer.buffer_size, optimize)]
            for name, a in _buffer_arrays(buffer).items()}
    with atomic_file(path) as f:
        np.savez(f, **rows, pos=np.int64(buffer.pos), full=np.bool_(buffer.full),
                 buffer_size=np.int64(buffer.buffer_size), kind=np.str_(type(buffer).__name__),
                 optimize_memory_usage=np.bool_(optimize))
    return path


def load_replay_buffer(buffer: Any, path: Any) -> int:
    """Fill the fresh SB3 replay `buffer` (built by the resumed model from its own
    spaces) with what `save_replay_buffer` kept at `path`; returns the transitions
    restored. Every member must be the buffer's own entry, dtype and row shape, sized
    as no more than the buffer holds (checked on the zip's directory and each array's
    header, before any array is read): anything else is a PolicyFileError naming the
    file and the entry."""
    import numpy as np

    def refuse(msg: str) -> PolicyFileError:
        return PolicyFileError(f"{path}: {msg}")

    want = _buffer_arrays(buffer)
    try:
        with zipfile.ZipFile(path) as z:
            members = {n[:-4] if n.endswith(".npy") else n: z.getinfo(n) for n in z.namelist()}
            missing = sorted((set(want) | set(_BUFFER_META)) - set(members))
            extra = sorted(set(members) - set(want) - set(_BUFFER_META))
            if missing or extra:
                raise refuse(f"is not this model's replay buffer: missing {missing}, unexpected {extra}")
            for name, info in members.items():
                limit = (want[name].nbytes if name in want else 64) + 4096  # the .npy header's few hundred bytes
                if info.file_size > limit:
                    raise refuse(f"{name!r} takes {info.file_size} bytes, more than the {limit} this buffer holds")
            def header(name: str) -> tuple[tuple[int, ...], Any]:
                with z.open(members[name]) as f:
                    version = np.lib.format.read_magic(f)
                    read = {(1, 0): np.lib.format.read_array_header_1_0,
                            (2, 0): np.lib.format.read_array_header_2_0}.get(version)
                    if read is None:
                        raise refuse(f"{name!r} is an .npy of version {version}, not the 1.0 or 2.0 numpy writes")
                    shape, _, dtype = read(f)
                return shape, dtype

            meta = {}
            for name, kind in _BUFFER_META.items():
                shape, dtype = header(name)
                if shape != () or dtype.kind != kind:
                    raise refuse(f"{name!r} must be a single {dict(i='integer', b='bool', U='string')[kind]}, "
                                 f"got {dtype} {shape}")
                with z.open(members[name]) as f:
                    meta[name] = np.lib.format.read_array(f, allow_pickle=False).item()
            if meta["kind"] != type(buffer).__name__:
                raise refuse(f"is a {meta['kind']}, the resumed model's buffer a {type(buffer).__name__}")
            size, pos, full = int(meta["buffer_size"]), int(meta["pos"]), bool(meta["full"])
            optimize = bool(meta["optimize_memory_usage"])
            if size != buffer.buffer_size or optimize != bool(getattr(buffer, "optimize_memory_usage", False)):
                raise refuse(f"was a buffer of {size} rows (optimize_memory_usage={optimize}), the resumed model's "
                             f"holds {buffer.buffer_size} ({getattr(buffer, 'optimize_memory_usage', False)}): "
                             "buffer_size, n_envs and optimize_memory_usage must be the run's own")
            if not 0 <= pos < size:
                raise refuse(f"position {pos} is outside its {size} rows")
            saved = {}
            for name, target in want.items():
                shape, dtype = header(name)
                rows = _rows(name, pos, full, size, optimize)
                if dtype != target.dtype or shape != (rows, *target.shape[1:]):
                    raise refuse(f"{name!r} is {dtype} {shape}, expected {target.dtype} {(rows, *target.shape[1:])}")
                with z.open(members[name]) as f:
                    a = np.lib.format.read_array(f, allow_pickle=False)
                if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
                    raise refuse(f"{name!r} holds non-finite values")
                saved[name] = a
    except PolicyFileError:
        raise
    except Exception as exc:  # not a zip, a damaged member, an object array (allow_pickle=False)
        raise refuse(f"not a readable replay buffer ({exc.__class__.__name__}: {exc})") from exc
    for name, a in saved.items():
        want[name][:len(a)] = a
    buffer.pos, buffer.full = pos, full
    return (size if full else pos) * buffer.n_envs
