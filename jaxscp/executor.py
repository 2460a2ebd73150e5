"""Executors for the Monte Carlo evaluator's tasks (chunks of samples, cvxpy flights): a local
process pool, or a `dask.distributed` scheduler. Both run a top-level (picklable) function over a
list of tasks and return the results in task order; what a task computes must not depend on
where it ran (`check_devices`)."""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import re
import signal
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import Any, Protocol

from jaxscp.config import ConfigError

CONNECT_TIMEOUT_S = 5.0  # s, how long a scheduler may take to answer before the run gives up
_ADDRESS = re.compile(r"^(tcp|tls|inproc|ucx|ws|wss)://[^\s/]+$")


def cpu_count() -> int:
    """CPU cores this process may run on."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def idle_cores(window: float = 0.05) -> float:
    """Cores idle over the next `window` seconds, machine-wide, at most `cpu_count()`: from
    /proc/stat where there is one, else the cores less the 1-minute load average."""
    try:
        before = _cpu_ticks()
        time.sleep(window)
        after = _cpu_ticks()
    except (OSError, ValueError, IndexError):
        load = os.getloadavg()[0] if hasattr(os, "getloadavg") else 0.0
        return max(0.0, cpu_count() - load)
    idle, total = after[0] - before[0], after[1] - before[1]
    machine = os.cpu_count() or 1
    return min(float(cpu_count()), machine * idle / total) if total > 0 else float(cpu_count())


def _cpu_ticks() -> tuple[int, int]:
    """(idle + iowait, all) clock ticks of every core since boot (Linux)."""
    with open("/proc/stat") as f:
        fields = [int(v) for v in f.readline().split()[1:9]]  # user .. steal; guests are in user
    return fields[3] + fields[4], sum(fields)


def check_address(address: str, field: str = "scheduler") -> None:
    """Raise ConfigError unless `address` looks like a scheduler address, e.g. tcp://HOST:PORT."""
    if not _ADDRESS.match(address):
        raise ConfigError(
            f"{field}: expected a scheduler address like tcp://HOST:PORT, got {address!r}"
        )


def check_devices(expected: int) -> None:
    """Raise RuntimeError unless this process sees `expected` XLA devices, the count of the
    process that sent the task: a sharded chunk's last digits depend on it (set
    XLA_FLAGS=--xla_force_host_platform_device_count on the workers as the CLI does here)."""
    import jax

    if jax.device_count() != expected:
        raise RuntimeError(
            f"this worker has {jax.device_count()} XLA devices, the process that sent the "
            f"task {expected}: set XLA_FLAGS=--xla_force_host_platform_device_count="
            f"{expected} on the workers, so that a chunk flies as it would there"
        )


class Executor(Protocol):
    """Runs `fn` over tasks; results in task order. Use as a context manager."""

    description: str
    n_workers: int

    def map(
        self, fn: Callable[[Any], Any], tasks: Sequence[Any], on_result: Callable | None = None
    ) -> list[Any]: ...

    def close(self) -> None: ...

    def __enter__(self) -> Executor: ...

    def __exit__(self, *exc: object) -> None: ...


def _collect(results: Iterable[Any], on_result: Callable | None) -> list[Any]:
    """The results in order, `on_result(result)` called as each arrives."""
    out = []
    for result in results:
        out.append(result)
        if on_result is not None:
            on_result(result)
    return out


@contextlib.contextmanager
def sigint_held_from_children():
    """Block SIGINT in this thread while worker processes start: they inherit the blocked
    signal, so a Ctrl-C sent to the whole process group reaches only this process, which
    stops the workers. A SIGINT that arrives meanwhile is delivered when the block ends (an
    ignored one would be lost). From the main thread only."""
    if threading.current_thread() is not threading.main_thread() or not hasattr(
        signal, "pthread_sigmask"
    ):
        yield
        return
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)


class LocalExecutor:
    """A pool of `workers` processes started with `spawn` (JAX is not fork-safe); one worker
    runs the tasks in this process. Workers start at the first `map`."""

    def __init__(self, workers: int):
        if workers < 1:
            raise ConfigError(f"workers: must be >= 1, got {workers}")
        self.n_workers = workers
        self.description = (
            "in-process (1 worker)" if workers == 1 else f"local process pool, {workers} workers"
        )
        self._pool: ProcessPoolExecutor | None = None

    def map(
        self, fn: Callable[[Any], Any], tasks: Sequence[Any], on_result: Callable | None = None
    ) -> list[Any]:
        """`fn(task)` for every task, in task order; `on_result(result)` as each arrives."""
        if self.n_workers == 1:
            return _collect((fn(task) for task in tasks), on_result)
        if self._pool is None:
            self._pool = ProcessPoolExecutor(
                max_workers=self.n_workers, mp_context=multiprocessing.get_context("spawn")
            )
        with sigint_held_from_children():  # workers start on submit
            futures = [self._pool.submit(fn, task) for task in tasks]
        try:
            return _collect((future.result() for future in futures), on_result)
        finally:
            for future in futures:
                future.cancel()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def __enter__(self) -> LocalExecutor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class DaskExecutor:
    """Tasks through the `dask.distributed` scheduler at `address`. Connects on construction and
    raises a one-line ConfigError when the scheduler cannot be reached within `timeout` s."""

    def __init__(self, address: str, timeout: float = CONNECT_TIMEOUT_S):
        check_address(address)
        try:
            from distributed import Client
        except ImportError as err:  # pragma: no cover - a declared dependency
            raise ConfigError(f"scheduler: needs the distributed package ({err})") from None
        try:
            self._client = Client(address, timeout=timeout, set_as_default=False)
        except Exception as err:  # any failure to connect is the same bad input
            reason = (str(err).strip().splitlines() or [type(err).__name__])[0]
            raise ConfigError(f"scheduler {address}: cannot connect ({reason})") from None
        self.address = address
        self.n_workers = max(1, sum(self._client.nthreads().values()))
        self.description = f"dask scheduler {address}, {self.n_workers} worker threads"

    def map(
        self, fn: Callable[[Any], Any], tasks: Sequence[Any], on_result: Callable | None = None
    ) -> list[Any]:
        """`fn(task)` for every task on the cluster, in task order; `on_result` as above."""
        futures = self._client.map(fn, list(tasks), pure=False)
        try:
            return _collect((future.result() for future in futures), on_result)
        finally:
            self._client.cancel(futures)

    def close(self) -> None:
        self._client.close()

    def __enter__(self) -> DaskExecutor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_executor(scheduler: str, workers: int) -> LocalExecutor | DaskExecutor:
    """The dask executor at `scheduler`, or with "" a local pool of `workers` processes
    (0: one per CPU core)."""
    if scheduler:
        return DaskExecutor(scheduler)
    return LocalExecutor(workers or cpu_count())
