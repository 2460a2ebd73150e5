"""Executors: task order, where tasks run, errors, and a scheduler that cannot be reached."""

import os
import signal
import socket
import threading
import time

import pytest

from jaxscp.config import ConfigError
from jaxscp.executor import (
    DaskExecutor,
    LocalExecutor,
    check_address,
    check_devices,
    cpu_count,
    open_executor,
    sigint_held_from_children,
)


def square_late(t: int) -> tuple[int, int]:
    """t squared and the worker's process id, the early tasks finishing last."""
    time.sleep(0.05 * (4 - t))
    return t * t, os.getpid()


def fail_on_two(t: int) -> int:
    if t == 2:
        raise ValueError("task 2 fails")
    return t


def sigint_held(_: int) -> bool:
    """Whether this worker never receives SIGINT (blocked, as the parent held it when the
    worker started)."""
    return signal.SIGINT in signal.pthread_sigmask(signal.SIG_BLOCK, set())


def test_pool_workers_never_see_sigint_and_the_parent_keeps_its_handler():
    """Workers are started with SIGINT blocked; the parent's handler and mask are as before,
    and a SIGINT that comes while the workers start is delivered to the parent after."""
    caught = []

    def handler(signum, frame):
        caught.append(signum)

    previous = signal.signal(signal.SIGINT, handler)
    try:
        with LocalExecutor(2) as ex:
            with sigint_held_from_children():
                signal.pthread_kill(threading.main_thread().ident, signal.SIGINT)
                assert caught == []  # held
            assert caught == [signal.SIGINT]  # delivered once the block ends
            assert ex.map(sigint_held, [0, 1, 2, 3]) == [True] * 4
        assert signal.getsignal(signal.SIGINT) is handler
        assert signal.SIGINT not in signal.pthread_sigmask(signal.SIG_BLOCK, set())
    finally:
        signal.signal(signal.SIGINT, previous)


def closed_port() -> int:
    """A local TCP port with nothing listening on it."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def cluster():
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
    ) as c:
        yield c


def test_local_pool_keeps_task_order_and_runs_elsewhere():
    seen = []
    with LocalExecutor(2) as ex:
        out = ex.map(square_late, range(5), on_result=seen.append)
    assert [r for r, _ in out] == [0, 1, 4, 9, 16]
    assert seen == out
    assert all(pid != os.getpid() for _, pid in out)


def test_one_worker_runs_in_this_process():
    with LocalExecutor(1) as ex:
        out = ex.map(square_late, [3, 1])
    assert out == [(9, os.getpid()), (1, os.getpid())]


@pytest.mark.parametrize("workers", [1, 2])
def test_a_failing_task_raises_its_error(workers):
    with LocalExecutor(workers) as ex, pytest.raises(ValueError, match="task 2 fails"):
        ex.map(fail_on_two, range(4))


def test_dask_executor_keeps_task_order(cluster):
    with DaskExecutor(cluster.scheduler_address) as ex:
        assert ex.n_workers == 2
        out = ex.map(square_late, range(5))
    assert [r for r, _ in out] == [0, 1, 4, 9, 16]
    assert os.getpid() not in {pid for _, pid in out}


def test_unreachable_scheduler_is_a_one_line_error_within_the_timeout():
    address = f"tcp://127.0.0.1:{closed_port()}"
    t0 = time.perf_counter()
    with pytest.raises(ConfigError, match="cannot connect") as err:
        DaskExecutor(address, timeout=1.0)
    assert time.perf_counter() - t0 < 10.0
    assert str(err.value).startswith(f"scheduler {address}: cannot connect (")
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("address", ["localhost:8786", "tcp://", "tcp://host:1/x", "", "tcp://a b"])
def test_bad_addresses(address):
    with pytest.raises(ConfigError, match="scheduler: expected a scheduler address"):
        check_address(address)


def test_open_executor_picks_the_pool():
    ex = open_executor("", 0)
    assert isinstance(ex, LocalExecutor) and ex.n_workers == cpu_count()
    assert open_executor("", 3).n_workers == 3
    with pytest.raises(ConfigError, match="workers: must be >= 1"):
        LocalExecutor(0)


def test_a_task_from_a_process_with_other_devices_is_refused():
    import jax

    check_devices(jax.device_count())
    with pytest.raises(RuntimeError, match="xla_force_host_platform_device_count="):
        check_devices(jax.device_count() + 1)
