"""Environments in worker processes, so that emulation overlaps the actor's inference.

ale-py holds the GIL while it emulates: two threads stepping two games run one after the other.
Each worker process here owns a share of the environments (built by a picklable `make_env`),
steps them on request and writes their observations into shared memory; only the actions,
rewards and small `info` dicts cross the pipe. The workers are split into two groups, so that
the hierarchical loop chooses one group's actions while the other group steps (Sample Factory's
double-buffered sampling).

Workers ignore SIGINT (a Ctrl-C reaches the whole process group; the actor stops them), exit
when their pipe closes (the actor is gone), and every wait on them is bounded: a worker that
dies, fails or falls silent raises `EnvWorkerError` instead of hanging the actor.
"""

from __future__ import annotations

import contextlib
import itertools
import multiprocessing
import signal
import traceback
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from multiprocessing import connection, shared_memory
from multiprocessing.process import BaseProcess
from typing import Any

import numpy as np

from hdqn.common.algo.loop import StepResult

START_TIMEOUT_S = 120.0  # a spawned worker imports torch, ale-py and OpenCV, on a loaded host
REPLY_TIMEOUT_S = 30.0  # a step or a reset takes milliseconds: this long is a hang
STOP_TIMEOUT_S = 5.0


class EnvWorkerError(RuntimeError):
    """An environment worker died, raised, or did not answer in time."""


def _serve(make_env: Callable[[], Any], n_envs: int, conn: connection.Connection) -> None:
    """A worker's life: build the environments, then answer requests until told to stop."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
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
    slots = np.ndarray((n_envs, *space.shape), space.dtype, buffer=memory.buf)
    try:
        _answer(envs, slots, conn)
    finally:
        del slots  # the buffer cannot close while an array views it
        memory.close()
        for env in envs:
            env.close()


def _answer(envs: list[Any], slots: np.ndarray, conn: connection.Connection) -> None:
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
                    slots[local] = observation
                    replies.append((float(reward), bool(terminated), bool(truncated), info))
                conn.send(("ok", replies))
            else:
                observation, info = envs[request[1]].reset(seed=request[2])
                slots[request[1]] = observation
                conn.send(("ok", info))
        except Exception:
            conn.send(("error", traceback.format_exc()))


@dataclass
class _Worker:
    number: int
    process: BaseProcess
    conn: connection.Connection
    first: int  # the global index of its first environment
    n_envs: int
    memory: shared_memory.SharedMemory | None = None
    slots: np.ndarray | None = None  # (n_envs, *observation shape), in `memory`
    pending: int = 0  # requests sent and not yet answered


class EnvPool:
    """`n_envs` environments in `n_workers` processes, as the loop's `EnvBatch`.

    Worker k owns a contiguous run of indices; the first half of the workers makes group A,
    the rest group B (one worker: one group, no overlap). Observations come back as copies
    of the shared slots, so the loop may keep them.
    """

    def __init__(self, make_env: Callable[[], Any], n_envs: int, n_workers: int) -> None:
        if n_envs < 1 or n_workers < 1:
            raise ValueError(f"an env pool needs at least one env and one worker, got "
                             f"{n_envs} env(s) and {n_workers} worker(s)")
        n_workers = min(n_workers, n_envs)
        context = multiprocessing.get_context("spawn")
        bounds = np.linspace(0, n_envs, n_workers + 1).round().astype(int)
        self._workers: list[_Worker] = []
        self._owner: list[tuple[_Worker, int]] = []  # per env: its worker, its local index
        # per step_async not yet waited for: (worker, positions in the request, local indices)
        self._waiting: deque[list[tuple[_Worker, list[int], list[int]]]] = deque()
        self._closed = False
        try:
            for number, (first, end) in enumerate(itertools.pairwise(bounds)):
                here, there = context.Pipe()
                process = context.Process(target=_serve, args=(make_env, end - first, there),
                                          name=f"env-worker-{number}", daemon=True)
                process.start()
                there.close()
                worker = _Worker(number, process, here, int(first), int(end - first))
                self._workers.append(worker)
                self._owner += [(worker, local) for local in range(worker.n_envs)]
            for worker in self._workers:  # the workers start in parallel
                shape, dtype = self._receive(worker, START_TIMEOUT_S, "start")
                worker.memory = shared_memory.SharedMemory(
                    create=True, size=max(1, worker.n_envs * int(np.prod(shape))
                                          * np.dtype(dtype).itemsize))
                worker.slots = np.ndarray((worker.n_envs, *shape), dtype,
                                          buffer=worker.memory.buf)
                worker.conn.send(worker.memory.name)
        except BaseException:
            self.close()
            raise
        half = (len(self._workers) + 1) // 2
        halves = [self._workers[:half], self._workers[half:]]
        self.groups = tuple(tuple(index for worker in workers
                                  for index in range(worker.first, worker.first + worker.n_envs))
                            for workers in halves if workers)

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
        worker, local = self._owner[index]
        if worker.pending:
            raise RuntimeError(f"env {index} reset while its worker has steps in flight")
        self._send(worker, ("reset", local, seed), f"reset env {index}")
        info = self._receive(worker, REPLY_TIMEOUT_S, f"reset env {index}")
        return worker.slots[local].copy(), info

    def step_async(self, indices: Sequence[int], actions: Sequence[int]) -> None:
        """One request to each worker concerned; the replies are read by `step_wait`."""
        requests: dict[int, tuple[_Worker, list[int], list[int], list[int]]] = {}
        for position, (index, action) in enumerate(zip(indices, actions, strict=True)):
            worker, local = self._owner[index]
            request = requests.setdefault(worker.number, (worker, [], [], []))
            request[1].append(position)
            request[2].append(local)
            request[3].append(int(action))
        for worker, _, locals_, worker_actions in requests.values():
            self._send(worker, ("step", locals_, worker_actions), f"step {len(locals_)} env(s)")
            worker.pending += 1
        self._waiting.append([request[:3] for request in requests.values()])

    def step_wait(self) -> list[StepResult]:
        waiting = self._waiting.popleft()
        results: list[StepResult | None] = [None] * sum(len(w[1]) for w in waiting)
        for worker, positions, locals_ in waiting:
            replies = self._receive(worker, REPLY_TIMEOUT_S, f"step {len(locals_)} env(s)")
            worker.pending -= 1
            for position, local, (reward, terminated, truncated, info) in zip(
                    positions, locals_, replies, strict=True):
                results[position] = (worker.slots[local].copy(), reward, terminated,
                                     truncated, info)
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
