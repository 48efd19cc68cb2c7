"""Environments in worker processes, so that emulation overlaps the actor's inference.

ale-py holds the GIL while it emulates: two threads stepping two games run one after the other.
Each worker process here owns a share of the environments (built by a picklable `make_env`),
steps them on request and writes their observations into shared memory; only the actions,
rewards and small `info` dicts cross the pipe. The environments make two groups, halves of the
indices, and every worker holds some of each (Sample Factory's double-buffered sampling): the
hierarchical loop chooses one group's actions while the workers step the other group, and a
worker finds the next group's request queued when it finishes one. On two cores one worker
fits: the actor infers on one core while the worker emulates on the other.

An episode that ends is reset in its worker at once (seed None), so that a reset never waits
behind the other group's steps: `reset(index, None)` right after the end returns that reset.

Workers ignore SIGINT (a Ctrl-C reaches the whole process group; the actor stops them), exit
when their pipe closes (the actor is gone), and every wait on them is bounded: a worker that
dies, fails or falls silent raises `EnvWorkerError` instead of hanging the actor.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import signal
import traceback
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from multiprocessing import connection, shared_memory
from multiprocessing.process import BaseProcess
from typing import Any

import cv2
import numpy as np

from hdqn.common.algo.loop import StepResult

START_TIMEOUT_S = 120.0  # a spawned worker imports torch, ale-py and OpenCV, on a loaded host
REPLY_TIMEOUT_S = 30.0  # a step or a reset takes milliseconds: this long is a hang
STOP_TIMEOUT_S = 5.0


class EnvWorkerError(RuntimeError):
    """An environment worker died, raised, or did not answer in time."""


def _serve(make_env: Callable[[], Any], n_envs: int, conn: connection.Connection) -> None:
    """A worker's life: build the environments, then answer requests until told to stop.

    A worker is meant to take one core: OpenCV's thread pool, which would spread each small
    resize over every core, would take time from the actor's inference on another."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    cv2.setNumThreads(1)
    try:
        envs = [make_env() for _ in range(n_envs)]
        space = envs[0].observation_space
        conn.send(("ok", (tuple(space.shape), np.dtype(space.dtype).str)))
    except Exception:
        conn.send(("error", traceback.format_exc()))
        return
    try:
        memory = shared_memory.SharedMemory(name=conn.recv())
    except (EOFError, OSError):  # the actor is gone
        return
    slots = np.ndarray((n_envs, 2, *space.shape), space.dtype, buffer=memory.buf)
    try:
        _answer(envs, slots, conn)
    finally:
        del slots  # the buffer cannot close while an array views it
        memory.close()
        for env in envs:
            env.close()


def _answer(envs: list[Any], slots: np.ndarray, conn: connection.Connection) -> None:
    """Steps write slot 0 of their env, the reset that follows an episode's end slot 1."""
    while True:
        try:
            request = conn.recv()
        except (EOFError, OSError):  # the actor is gone
            return
        if request[0] == "close":
            return
        try:
            if request[0] == "step":
                replies = []
                for local, action in zip(request[1], request[2], strict=True):
                    observation, reward, terminated, truncated, info = envs[local].step(action)
                    slots[local, 0] = observation
                    reset_info = None
                    if terminated or truncated:
                        slots[local, 1], reset_info = envs[local].reset()
                    replies.append((float(reward), bool(terminated), bool(truncated), info,
                                    reset_info))
                conn.send(("ok", replies))
            else:
                observation, info = envs[request[1]].reset(seed=request[2])
                slots[request[1], 1] = observation
                conn.send(("ok", info))
        except Exception:
            conn.send(("error", traceback.format_exc()))


@dataclass
class _Worker:
    number: int
    process: BaseProcess
    conn: connection.Connection
    n_envs: int
    memory: shared_memory.SharedMemory | None = None
    slots: np.ndarray | None = None  # (n_envs, step | reset, *observation shape), in `memory`
    pending: int = 0  # requests sent and not yet answered


class EnvPool:
    """`n_envs` environments in `n_workers` processes, as the loop's `EnvBatch`.

    The groups are the first and the second half of the indices (one env: one group); each
    group is cut into contiguous runs, one per worker. Observations come back as copies of the
    shared slots, so the loop may keep them.
    """

    def __init__(self, make_env: Callable[[], Any], n_envs: int, n_workers: int) -> None:
        if n_envs < 1 or n_workers < 1:
            raise ValueError(f"an env pool needs at least one env and one worker, got "
                             f"{n_envs} env(s) and {n_workers} worker(s)")
        half = (n_envs + 1) // 2
        self.groups = tuple(group for group in (tuple(range(half)), tuple(range(half, n_envs)))
                            if group)
        n_workers = min(n_workers, len(self.groups[0]))
        runs = [np.array_split(np.array(group), n_workers) for group in self.groups]
        owned = [[int(index) for group_runs in runs for index in group_runs[number]]
                 for number in range(n_workers)]
        context = multiprocessing.get_context("spawn")
        self._workers: list[_Worker] = []
        self._owner: list[tuple[_Worker, int]] = []  # per env: its worker, its local index
        self._resets: dict[int, tuple[np.ndarray, Mapping[str, Any]]] = {}  # done at episode end
        # per step_async not yet waited for, per worker: (position in the request, index) and
        # local index of each env it steps
        self._waiting: deque[list[tuple[_Worker, list[tuple[int, int]], list[int]]]] = deque()
        self._closed = False
        try:
            for number, indices in enumerate(owned):
                here, there = context.Pipe()
                process = context.Process(target=_serve, args=(make_env, len(indices), there),
                                          name=f"env-worker-{number}", daemon=True)
                process.start()
                there.close()
                self._workers.append(_Worker(number, process, here, len(indices)))
            places = {index: (worker, local) for worker, indices in
                      zip(self._workers, owned, strict=True)
                      for local, index in enumerate(indices)}
            self._owner = [places[index] for index in range(n_envs)]
            for worker in self._workers:  # the workers start in parallel
                shape, dtype = self._receive(worker, START_TIMEOUT_S, "start")
                worker.memory = shared_memory.SharedMemory(
                    create=True, size=worker.n_envs * 2 * int(np.prod(shape))
                    * np.dtype(dtype).itemsize)
                worker.slots = np.ndarray((worker.n_envs, 2, *shape), dtype,
                                          buffer=worker.memory.buf)
                worker.conn.send(worker.memory.name)
        except BaseException:
            self.close()
            raise

    @property
    def pids(self) -> list[int]:
        return [worker.process.pid for worker in self._workers]

    def __len__(self) -> int:
        return len(self._owner)

    def _receive(self, worker: _Worker, timeout_s: float, what: str) -> Any:
        """The worker's next reply, or EnvWorkerError when it dies, raises or stays silent."""
        ready = connection.wait([worker.conn, worker.process.sentinel], timeout_s)
        if worker.conn in ready:
            try:
                status, value = worker.conn.recv()
            except (EOFError, OSError):  # its end of the pipe is closed
                status, value = "died", None
            if status == "ok":
                return value
            if status == "error":
                raise EnvWorkerError(f"env worker {worker.number} (pid {worker.process.pid}) "
                                     f"failed to {what}:\n{value}")
        if ready:
            worker.process.join(STOP_TIMEOUT_S)
            raise EnvWorkerError(f"env worker {worker.number} (pid {worker.process.pid}) died "
                                 f"(exit code {worker.process.exitcode}) while asked to {what}")
        raise EnvWorkerError(f"env worker {worker.number} (pid {worker.process.pid}) did not "
                             f"answer in {timeout_s:.0f} s when asked to {what}")

    def _send(self, worker: _Worker, request: tuple, what: str) -> None:
        try:
            worker.conn.send(request)
        except OSError:  # its end of the pipe is closed: it died
            worker.process.join(STOP_TIMEOUT_S)
            raise EnvWorkerError(f"env worker {worker.number} (pid {worker.process.pid}) died "
                                 f"(exit code {worker.process.exitcode}) before it was asked "
                                 f"to {what}") from None

    def reset(self, index: int, seed: int | None) -> tuple[np.ndarray, Mapping[str, Any]]:
        """Right after an episode's end with seed None: the reset its worker did then."""
        done = self._resets.pop(index, None)
        if done is not None and seed is None:
            return done
        worker, local = self._owner[index]
        if worker.pending:
            raise RuntimeError(f"env {index} reset while its worker has steps in flight")
        self._send(worker, ("reset", local, seed), f"reset env {index}")
        info = self._receive(worker, REPLY_TIMEOUT_S, f"reset env {index}")
        return worker.slots[local, 1].copy(), info

    def step_async(self, indices: Sequence[int], actions: Sequence[int]) -> None:
        """One request to each worker concerned; the replies are read by `step_wait`."""
        requests: dict[int, tuple[_Worker, list[tuple[int, int]], list[int], list[int]]] = {}
        for position, (index, action) in enumerate(zip(indices, actions, strict=True)):
            worker, local = self._owner[index]
            request = requests.setdefault(worker.number, (worker, [], [], []))
            request[1].append((position, index))
            request[2].append(local)
            request[3].append(int(action))
        for worker, _, locals_, worker_actions in requests.values():
            self._send(worker, ("step", locals_, worker_actions), f"step {len(locals_)} env(s)")
            worker.pending += 1
        self._waiting.append([request[:3] for request in requests.values()])

    def step_wait(self) -> list[StepResult]:
        waiting = self._waiting.popleft()
        results: list[StepResult | None] = [None] * sum(len(w[1]) for w in waiting)
        for worker, places, locals_ in waiting:
            replies = self._receive(worker, REPLY_TIMEOUT_S, f"step {len(locals_)} env(s)")
            worker.pending -= 1
            for (position, index), local, reply in zip(places, locals_, replies, strict=True):
                reward, terminated, truncated, info, reset_info = reply
                results[position] = (worker.slots[local, 0].copy(), reward, terminated,
                                     truncated, info)
                self._resets.pop(index, None)
                if reset_info is not None:
                    self._resets[index] = (worker.slots[local, 1].copy(), reset_info)
        return results

    def close(self) -> None:
        """Stop every worker (asked, then terminated, then killed) and free the shared memory."""
        if self._closed:
            return
        self._closed = True
        for worker in self._workers:
            with contextlib.suppress(OSError):  # it may be gone already
                worker.conn.send(("close",))
        for worker in self._workers:
            worker.process.join(STOP_TIMEOUT_S)
            if worker.process.is_alive():
                worker.process.terminate()
                worker.process.join(STOP_TIMEOUT_S)
            if worker.process.is_alive():
                worker.process.kill()
                worker.process.join(STOP_TIMEOUT_S)
            worker.conn.close()
            worker.slots = None
            if worker.memory is not None:
                worker.memory.close()
                worker.memory.unlink()

    def __enter__(self) -> EnvPool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
