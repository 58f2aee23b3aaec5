"""A Gymnasium vector env whose worker processes each step several sub-envs.

    from softfinger_env.envs.workers import GroupedAsyncVectorEnv
    venv = GroupedAsyncVectorEnv([lambda: gym.make("SoftFingerReach-v0", obs_mode="image")] * 8, num_workers=2)

Gymnasium's `AsyncVectorEnv` runs one process a sub-env. On this project's 2-core
development machine a rendering sub-env's step took 1.4-1.9 ms in its own process, but 8
of them in 8 `AsyncVectorEnv` workers ran 573-701 steps/s: 2.9-3.5 ms of core time a
step (one env alone: 589 steps/s; Gymnasium's own throttle, `max_concurrency=2`, gave
443-729; one worker at a time, 324: 3.1 ms a step with no other worker running). Each
step of a worker also costs its messages, its shared-memory write and a turn on a core
among 8 processes. Here each worker steps its share of the sub-envs one after another,
so 8 sub-envs on 2 cores are 2 processes, not 8 (`python
benchmarks/bench_vector_workers.py` measures both layouts).

What it shares with `AsyncVectorEnv`: the NEXT_STEP autoreset, `reset(seed=...)` (an int
gives sub-env i `seed + i`), `options["reset_mask"]` (the others keep their episode and
their last observation), infos merged with Gymnasium's `_key` masks, `get_attr`,
`set_attr` and `call` (through each sub-env's wrappers, as `AsyncVectorEnv` does), and
observations handed back through shared memory. What it does not have: the split
`step_async` / `step_wait` and their timeouts. An exception a sub-env raises is raised
again here, the same type with the worker's traceback as its cause (and a note); a
worker that dies raises a RuntimeError naming it and its sub-envs, and so does every
later call but `close`.
"""

from __future__ import annotations

import multiprocessing as mp
import pickle
import traceback
from copy import deepcopy
from typing import Any, Callable, Sequence

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import (CloudpickleWrapper, batch_space, create_shared_memory, iterate,
                                    read_from_shared_memory, write_to_shared_memory)

# What a pipe to a dead process raises.
PIPE_ERRORS = (BrokenPipeError, EOFError, ConnectionResetError)


def _worker(group: range, env_fns: CloudpickleWrapper, shared_memory: Any, pipe: Any, parent_pipe: Any) -> None:
    """Serve the sub-envs `group` (global indices) made by `env_fns` until told to close."""
    parent_pipe.close()
    envs: list[gym.Env] = []
    try:
        envs = [fn() for fn in env_fns.fn]
        spaces_ = [(e.observation_space, e.action_space) for e in envs]
        for i, sp in zip(group, spaces_):
            if sp != spaces_[0]:
                raise RuntimeError(f"sub-env {i}'s spaces {sp} are not sub-env {group.start}'s {spaces_[0]}: "
                                   "a vector env's sub-envs share their spaces")
    except Exception as exc:  # noqa: BLE001  (sent to the main process, which raises it)
        pipe.send((False, transportable_error(exc)))
        return
    pipe.send((True, spaces_[0]))
    space = envs[0].observation_space
    autoreset = [False] * len(envs)

    def handle(command: str, data: Any) -> Any:
        if command == "reset":
            infos = []
            for k, (e, kwargs) in enumerate(zip(envs, data)):
                if kwargs is None:  # reset_mask: not this one
                    infos.append({})
                    continue
                obs, info = e.reset(**kwargs)
                write_to_shared_memory(space, group[k], obs, shared_memory)
                autoreset[k] = False
                infos.append(info)
            return infos
        if command == "step":
            out = []
            for k, (e, action) in enumerate(zip(envs, data)):
                if autoreset[k]:
                    obs, info = e.reset()
                    reward, terminated, truncated = 0.0, False, False
                else:
                    obs, reward, terminated, truncated, info = e.step(action)
                autoreset[k] = bool(terminated or truncated)
                write_to_shared_memory(space, group[k], obs, shared_memory)
                out.append((reward, terminated, truncated, info))
            return out
        if command == "call":
            name, args, kwargs = data
            result = []
            for e in envs:
                attr = e.get_wrapper_attr(name)
                result.append(attr(*args, **kwargs) if callable(attr) else attr)
            return result
        if command == "set_attr":
            name, values = data
            for e, value in zip(envs, values):
                e.set_wrapper_attr(name, value)
            return None
        raise ValueError(f"unknown command {command!r}")

    serve(pipe, handle, lambda: [e.close() for e in envs])


def serve(pipe: Any, handle: Callable[[str, Any], Any], close: Callable[[], Any]) -> None:
    """A worker's loop: answer each `(command, data)` from the main process with `(True,
    handle(command, data))` or `(False, transportable_error(...))`, until "close" (then
    `close()`, acknowledged) or until the main process is gone."""
    while True:
        try:
            command, data = pipe.recv()
        except PIPE_ERRORS:  # the main process is gone
            break
        if command == "close":
            close()
            pipe.send((True, None))
            break
        try:
            result = handle(command, data)
        except Exception as exc:  # noqa: BLE001  (raised again in the main process)
            pipe.send((False, transportable_error(exc)))
            continue
        try:
            pipe.send((True, result))
        except PIPE_ERRORS:  # the main process is gone
            break
        except Exception as exc:  # noqa: BLE001  a result that cannot be pickled: nothing was sent, its error goes instead
            pipe.send((False, transportable_error(exc)))


def worker_name(w: int, group: range, process: Any = None, env: str = "sub-env") -> str:
    """"worker 1 (sub-envs 4-7; exit code -9, killed by signal 9)": a worker, its envs
    and, for a `process` that has ended, how."""
    envs = f"{env} {group.start}" if len(group) == 1 else f"{env}s {group.start}-{group.stop - 1}"
    code = None if process is None else process.exitcode
    state = "" if code is None else f"; exit code {code}" + ("" if code >= 0 else f", killed by signal {-code}")
    return f"worker {w} ({envs}{state})"


def check_num_workers(num_workers: Any, num_envs: Any) -> int:
    """`num_workers` as a worker count for `num_envs` sub-envs (None: one per CPU this
    process may run on, at most `num_envs`), or a ValueError naming the bad value."""
    from perception.runtime import available_cpus

    if not (isinstance(num_envs, (int, np.integer)) and not isinstance(num_envs, bool) and num_envs >= 1):
        raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
    if num_workers is None:
        return min(int(num_envs), available_cpus())
    if not (isinstance(num_workers, (int, np.integer)) and not isinstance(num_workers, bool)
            and 1 <= num_workers <= num_envs):
        raise ValueError(f"num_workers must be an integer from 1 to the number of sub-envs ({num_envs}), "
                         f"got {num_workers!r}")
    return int(num_workers)


def split_envs(num_envs: int, num_workers: int) -> list[range]:
    """Contiguous groups of sub-envs, the first ones one larger where the split is uneven."""
    return [range(int(g[0]), int(g[-1]) + 1) for g in np.array_split(np.arange(num_envs), num_workers)]


def transportable_error(exc: BaseException) -> tuple[BaseException | str, str]:
    """An exception as it can travel to the main process: itself where it survives a
    pickle round trip, else its type and message."""
    trace = traceback.format_exc()
    try:
        pickle.loads(pickle.dumps(exc))
        return exc, trace
    except Exception:  # noqa: BLE001
        return f"{type(exc).__name__}: {exc}", trace


class RemoteTraceback(Exception):
    """The traceback of an exception raised in a worker process (its `__cause__`)."""


class WorkerPool:
    """Worker processes, each serving a group of envs over a pipe: `target(group,
    *extra, pipe, parent_pipe)` answers every `(command, data)` with `(True, result)` or
    `(False, transportable_error(...))`, and first with `(True, spaces)` once its envs
    are made. A worker that dies breaks the pool: every later call but `stop` raises,
    naming it (no call is sent that could leave an answer unread in a pipe)."""

    def __init__(self, target: Callable[..., None], groups: list[range], extra: Callable[[range], tuple],
                 context: str | None, daemon: bool, owner: str, env_word: str) -> None:
        self.groups, self.owner, self.env_word = groups, owner, env_word
        self.pipes: list[Any] = []
        self.processes: list[Any] = []
        self.broken: str | None = None
        self.stopped = False
        ctx = mp.get_context(context)
        try:
            for w, group in enumerate(groups):
                parent, child = ctx.Pipe()
                proc = ctx.Process(target=target, name=f"{owner}-worker-{w}", daemon=daemon,
                                   args=(group, *extra(group), child, parent))
                self.pipes.append(parent)
                self.processes.append(proc)
                proc.start()
                child.close()
            self.first_answers = [self._recv(w) for w in range(len(groups))]
        except BaseException:
            self.stop(terminate=True)
            raise

    def who(self, w: int) -> str:
        return worker_name(w, self.groups[w], self.processes[w], self.env_word)

    def _died(self, w: int, exc: BaseException) -> RuntimeError:
        self.processes[w].join(timeout=5)
        self.broken = f"{self.who(w)} of the vector env died; close it and make a new one"
        err = RuntimeError(self.broken)
        err.__cause__ = exc
        return err

    def _recv(self, w: int) -> Any:
        try:
            ok, payload = self.pipes[w].recv()
        except PIPE_ERRORS as exc:
            raise self._died(w, exc) from exc
        if not ok:
            exc, trace = payload
            exc = RuntimeError(exc) if isinstance(exc, str) else exc
            where = f"raised in {worker_name(w, self.groups[w], None, self.env_word)}:\n{trace}"
            if hasattr(exc, "add_note"):  # Python 3.11+
                exc.add_note(where)
            raise exc from RemoteTraceback(where)
        return payload

    def ask(self, command: str, per_worker: dict[int, Any]) -> dict[int, Any]:
        """Send each worker in `per_worker` its `(command, data)`, then read every answer;
        the first error is raised once all have answered."""
        self.send(command, per_worker)
        return self.collect(list(per_worker))

    def send(self, command: str, per_worker: dict[int, Any]) -> None:
        if self.stopped:
            raise RuntimeError(f"{self.owner}: the vector env is closed")
        if self.broken:
            raise RuntimeError(f"{self.owner}: {self.broken}")
        for w in per_worker:  # all alive before any is sent to: then none is left with an answer to read
            if self.processes[w].exitcode is not None:
                raise self._died(w, EOFError(f"exit code {self.processes[w].exitcode}"))
        for w, data in per_worker.items():
            try:
                self.pipes[w].send((command, data))
            except PIPE_ERRORS as exc:
                raise self._died(w, exc) from exc

    def collect(self, workers: list[int]) -> dict[int, Any]:
        answers, error = {}, None
        for w in workers:
            try:
                answers[w] = self._recv(w)
            except Exception as exc:  # noqa: BLE001
                error = error or exc
        if error is not None:
            raise error
        return answers

    def stop(self, terminate: bool = False) -> None:
        """Close the workers' envs and end them (`terminate`: end them at once)."""
        self.stopped = True
        for pipe, proc in zip(self.pipes, self.processes):
            if not terminate and not self.broken and proc.is_alive():
                try:
                    pipe.send(("close", None))
                    if pipe.poll(30):
                        pipe.recv()
                except (*PIPE_ERRORS, OSError):
                    pass
            if proc.is_alive():
                proc.join(timeout=0 if terminate or self.broken else 30)
            if proc.is_alive():
                proc.terminate()
                proc.join(timeout=5)
            pipe.close()


class GroupedAsyncVectorEnv(VectorEnv):
    """`num_envs` sub-envs in `num_workers` processes, each stepping its share in turn.

    `env_fns`: one function a sub-env, as for `AsyncVectorEnv`. `num_workers`: the
    processes (default: one per CPU this process may run on, at most one a sub-env);
    sub-envs are split into contiguous groups, the first ones one larger where the
    split is uneven (5 on 2 workers: 0-2 and 3-4). `context`: multiprocessing's start
    method ("forkserver" by default: a fork of a process that has rendered would
    inherit its GL context). `copy`: return a copy of the observations (else views of
    the shared memory, overwritten by the next call).

    After a sub-env raised in `step` or `reset`, the sub-envs stepped before it in that
    call have moved on and the rest have not: `step` is refused until a `reset()` of
    every sub-env (Gymnasium's AsyncVectorEnv shuts the failing worker down instead).
    """

    def __init__(self, env_fns: Sequence[Callable[[], gym.Env]], num_workers: int | None = None,
                 context: str | None = "forkserver", daemon: bool = True, copy: bool = True) -> None:
        env_fns = list(env_fns)
        if not env_fns:
            raise ValueError("GroupedAsyncVectorEnv needs at least one env function, got none")
        self.num_envs = len(env_fns)
        self.num_workers = check_num_workers(num_workers, self.num_envs)
        self.copy = copy
        self.closed = False
        self.groups = split_envs(self.num_envs, self.num_workers)
        self._needs_reset: str | None = None
        # The spaces and metadata come from one sub-env made here and closed, as
        # AsyncVectorEnv does (a softfinger env makes its GL context at its first render).
        dummy = env_fns[0]()
        space, action_space = dummy.observation_space, dummy.action_space
        metadata, render_mode = dict(dummy.metadata), dummy.render_mode
        dummy.close()
        del dummy
        self.single_observation_space, self.single_action_space = space, action_space
        self.observation_space = batch_space(space, self.num_envs)
        self.action_space = batch_space(action_space, self.num_envs)
        self.metadata = metadata
        self.metadata["autoreset_mode"] = AutoresetMode.NEXT_STEP
        self.render_mode = render_mode
        self.spec = None  # as AsyncVectorEnv's: a sub-env's spec is not the vector env's
        ctx = mp.get_context(context)
        self._shared = create_shared_memory(space, n=self.num_envs, ctx=ctx)
        self._pool = WorkerPool(_worker, self.groups, lambda g: (CloudpickleWrapper([env_fns[i] for i in g]), self._shared),
                                context, daemon, "GroupedAsyncVectorEnv", "sub-env")
        for w, sp in enumerate(self._pool.first_answers):
            if sp != (space, action_space):
                self._pool.stop(terminate=True)
                raise RuntimeError(f"GroupedAsyncVectorEnv: {self._pool.who(w)}'s spaces {sp} are not the first "
                                   f"sub-env's {(space, action_space)}")
        self._observations = read_from_shared_memory(space, self._shared, n=self.num_envs)

    @property
    def processes(self) -> list[Any]:
        """The worker processes (`multiprocessing.Process`), one a group of sub-envs."""
        return self._pool.processes

    def _all(self, command: str, per_worker: list[Any]) -> list[Any]:
        answers = self._pool.ask(command, dict(enumerate(per_worker)))
        return [answers[w] for w in range(self.num_workers)]

    # ------------------------------------------------------------------ the VectorEnv API
    def reset(self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None):
        if seed is None:
            seeds: list[int | None] = [None] * self.num_envs
        elif isinstance(seed, (int, np.integer)):
            seeds = [int(seed) + i for i in range(self.num_envs)]
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"If seeds are passed as a list the length must match num_envs={self.num_envs} "
                                 f"but got length={len(seeds)}.")
        options = dict(options) if options is not None else None
        mask = np.ones(self.num_envs, dtype=bool)
        if options is not None and "reset_mask" in options:
            mask = options.pop("reset_mask")
            if not isinstance(mask, np.ndarray):
                raise TypeError(f"`options['reset_mask']` must be a numpy array, got {type(mask)}")
            if mask.shape != (self.num_envs,):
                raise ValueError(f"`options['reset_mask']` must have shape `({self.num_envs},)`, got {mask.shape}")
            if mask.dtype != np.bool_:
                raise TypeError(f"`options['reset_mask']` must have `dtype=np.bool_`, got {mask.dtype}")
            if not mask.any():
                raise ValueError("`options['reset_mask']` must contain a boolean array with at least one True value, "
                                 f"got reset_mask={mask}")
        kwargs = [{"seed": s, "options": options} if m else None for s, m in zip(seeds, mask)]
        try:
            answers = self._all("reset", [[kwargs[i] for i in g] for g in self.groups])
        except Exception:
            self._needs_reset = "a sub-env raised in reset"
            raise
        if mask.all():
            self._needs_reset = None
        infos: dict[str, Any] = {}
        for g, group_infos in zip(self.groups, answers):
            for i, info in zip(g, group_infos):
                infos = self._add_info(infos, info, i)
        return (deepcopy(self._observations) if self.copy else self._observations), infos

    def step(self, actions: Any):
        if self._needs_reset:
            raise RuntimeError(f"GroupedAsyncVectorEnv: {self._needs_reset}, so some sub-envs moved on and others did "
                               "not; reset() every sub-env before the next step")
        actions = list(iterate(self.action_space, actions))
        if len(actions) != self.num_envs:
            raise ValueError(f"expected {self.num_envs} actions, got {len(actions)}")
        try:
            answers = self._all("step", [[actions[i] for i in g] for g in self.groups])
        except Exception:
            self._needs_reset = "a sub-env raised in step"
            raise
        rewards, terminated, truncated, infos = [], [], [], {}
        for g, out in zip(self.groups, answers):
            for i, (r, te, tr, info) in zip(g, out):
                rewards.append(r)
                terminated.append(te)
                truncated.append(tr)
                infos = self._add_info(infos, info, i)
        return ((deepcopy(self._observations) if self.copy else self._observations),
                np.array(rewards, dtype=np.float64), np.array(terminated, dtype=np.bool_),
                np.array(truncated, dtype=np.bool_), infos)

    def call(self, name: str, *args: Any, **kwargs: Any) -> tuple[Any, ...]:
        """Call (or read, if not callable) `name` of every sub-env, through its wrappers."""
        if name in ("reset", "step", "close"):
            raise ValueError(f"call({name!r}) would bypass the vector env's autoreset and observations; "
                             f"use its own {name}()")
        return tuple(v for out in self._all("call", [(name, args, kwargs)] * self.num_workers) for v in out)

    def get_attr(self, name: str) -> tuple[Any, ...]:
        return self.call(name)

    def set_attr(self, name: str, values: list[Any] | tuple[Any, ...] | object) -> None:
        if not isinstance(values, (list, tuple)):
            values = [values] * self.num_envs
        if len(values) != self.num_envs:
            raise ValueError(f"values must be a list of length {self.num_envs} (the number of sub-envs), "
                             f"got length {len(values)}")
        self._all("set_attr", [(name, [values[i] for i in g]) for g in self.groups])

    @property
    def np_random_seed(self) -> tuple[int, ...]:
        """Each sub-env's `np_random_seed`, as Gymnasium's vector envs give them."""
        return self.get_attr("np_random_seed")

    @property
    def np_random(self) -> tuple[np.random.Generator, ...]:
        return self.get_attr("np_random")

    def render(self) -> tuple[Any, ...] | None:
        return self.call("render")

    def close_extras(self, timeout: float | None = None, terminate: bool = False, **kwargs: Any) -> None:
        """Close the sub-envs and end the workers (`terminate`, or a dead worker: end
        them at once)."""
        self._pool.stop(terminate=terminate)

    def __del__(self) -> None:
        if not getattr(self, "closed", True) and hasattr(self, "_pool"):
            try:
                self.close(terminate=True)
            except Exception:  # noqa: BLE001  (interpreter shutdown)
                pass


__all__ = ["PIPE_ERRORS", "GroupedAsyncVectorEnv", "RemoteTraceback", "WorkerPool", "check_num_workers", "split_envs",
           "serve", "transportable_error", "worker_name"]
