"""Where regression cases run: local worker processes or a Dask cluster.

An executor runs :class:`~linebackend.regression.RegressionCase` objects with a *runner* (a
picklable callable ``case -> CaseResult``, :func:`linebackend.regression.run_case` by default)
and yields ``(index, result)`` pairs **as cases finish**, so callers can report progress and
store each result at once (``linebackend sweep`` appends a row per case).

Both executors run every case in a process of its own, forked for that case alone, so a case
that crashes — an exception, ``os._exit``, a segfault in C++ — is a failed
:class:`~linebackend.regression.CaseResult` with the reason (traceback, exit code or signal) and
every other case still runs:

- :class:`LocalExecutor` (``--executor local``, the default): at most ``jobs`` forked worker
  processes at a time on this machine.
- :class:`DaskExecutor` (``--executor dask --scheduler ADDRESS|local[:N]``): each case is one
  ``dask.distributed`` task; the task forks the case's process inside the Dask worker (same
  isolation as locally, and the worker survives a crashing case). Tasks are submitted with
  ``retries=0``; if a Dask worker itself dies, the scheduler gives up on its task after
  ``distributed.scheduler.allowed-failures`` deaths (0 on the ``local`` cluster started here,
  the scheduler's setting on a real one) and the case fails with a ``KilledWorker`` reason
  instead of hanging. ``dask[distributed]`` is the optional extra ``linebackend[distributed]``.

The forked processes ignore SIGINT (an interrupt stops the client, which ends them) and, on
Linux, die with their parent (``PR_SET_PDEATHSIG``), so a killed client leaves no orphans.
The same case with the same seed gives the same metrics on either executor (both run the same
runner in a fresh fork).
"""

from __future__ import annotations

import contextlib
import importlib
import multiprocessing
import multiprocessing.connection
import os
import pickle
import signal
import sys
import time
import traceback
import uuid
import warnings
from collections.abc import Callable, Iterator, Sequence
from typing import TYPE_CHECKING, Any

from linebackend.errors import LineBackendError

if TYPE_CHECKING:
    from linebackend.regression import CaseResult, RegressionCase

Runner = Callable[["RegressionCase"], "CaseResult"]

#: What ``--executor dask`` needs, named in the error when it is missing.
DASK_INSTALL_HINT = 'pip install "linebackend[distributed]" (or: pip install "dask[distributed]")'

#: The modules :func:`linebackend.regression.run_case` imports, imported once in the parent so
#: that each forked case process does not pay for them again (≈ 0.8 s a case otherwise).
PREIMPORTED_MODULES = ("linebackend.datasets.synthetic", "linebackend.pipeline",
                       "linebackend.evaluation")

EXECUTORS = ("local", "dask")

#: Dask settings of the ``local`` cluster that keep its own processes off the cores the cases
#: run on. Measured on 2 cores running 2 cases at a time: the default statistical profiler (a
#: stack sample every 10 ms in each worker), 20 ms event-loop ticks, the 0.5 s system monitor and
#: work stealing cost the scheduler, nannies and workers ~4 s of CPU per 20 s of sweep (about a
#: tenth of the machine); with these, ~0.9 s. On a real cluster the same can be set for the
#: workers with environment variables, e.g. ``DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED=False``.
LOCAL_CLUSTER_CONFIG = {
    "distributed.worker.profile.enabled": False,
    "distributed.admin.tick.interval": "1s",
    "distributed.admin.system-monitor.interval": "2s",
    "distributed.scheduler.work-stealing": False,
}


def preimport() -> None:
    """Import :data:`PREIMPORTED_MODULES` in this process (best effort)."""
    for name in PREIMPORTED_MODULES:
        with contextlib.suppress(ImportError):
            importlib.import_module(name)


def describe_exit(code: int | None) -> str:
    """Return ``exit code N`` and, for a signal, its name: ``exit code -11 (SIGSEGV)``."""
    if code is None:
        return "no exit code"
    if code < 0:
        try:
            return f"exit code {code} ({signal.Signals(-code).name})"
        except ValueError:
            pass
    return f"exit code {code}"


def _die_with_parent(parent_pid: int) -> None:
    """In a fresh fork: ignore SIGINT, and on Linux receive SIGKILL when the parent dies."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    if sys.platform.startswith("linux"):
        with contextlib.suppress(Exception):
            import ctypes

            pr_set_pdeathsig = 1
            ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, int(signal.SIGKILL))
    if os.getppid() != parent_pid:  # the parent died before prctl took effect
        os._exit(1)


def call_runner(case: RegressionCase, runner: Runner) -> CaseResult:
    """Run one case in this process; an exception becomes a failed result with its traceback."""
    from linebackend.regression import CaseResult

    try:
        return runner(case)
    except BaseException:  # noqa: BLE001 - every failure of a case is reported, not raised
        return CaseResult(case, error=traceback.format_exc())


def _crashed(case: RegressionCase, code: int | None, where: str = "worker process") -> CaseResult:
    from linebackend.regression import CaseResult

    return CaseResult(case, error=f"{where} died with {describe_exit(code)} "
                                  "(a crash outside Python?)")


# -- local worker processes ------------------------------------------------------------------------

def _local_worker(case: RegressionCase, runner: Runner, conn, parent_pid: int) -> None:
    _die_with_parent(parent_pid)
    conn.send(call_runner(case, runner))
    conn.close()


class LocalExecutor:
    """Forked worker processes on this machine, at most ``jobs`` at a time."""

    name = "local"

    def __init__(self, jobs: int = 1) -> None:
        self.jobs = max(1, int(jobs))

    def __enter__(self) -> LocalExecutor:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def close(self) -> None:
        """Nothing to release (processes end with their cases)."""

    def describe(self) -> str:
        """One line for logs: what runs where."""
        return f"local executor, {self.jobs} worker process{'es' if self.jobs > 1 else ''}"

    def as_completed(self, cases: Sequence[RegressionCase],
                     runner: Runner) -> Iterator[tuple[int, CaseResult]]:
        """Yield ``(index into cases, result)`` as each case finishes.

        Closing the generator early (an interrupt, an exception in the caller) ends the
        processes still running.
        """
        context = multiprocessing.get_context("fork" if os.name == "posix" else "spawn")
        if context.get_start_method() == "fork":
            preimport()
        pending = list(enumerate(cases))
        pending.reverse()
        running: dict[int, tuple[Any, Any, float]] = {}
        try:
            while pending or running:
                while pending and len(running) < self.jobs:
                    index, case = pending.pop()
                    receiver, sender = context.Pipe(duplex=False)
                    process = context.Process(target=_local_worker,
                                              args=(case, runner, sender, os.getpid()),
                                              daemon=True)
                    process.start()
                    sender.close()
                    running[index] = (process, receiver, time.perf_counter())
                ready = multiprocessing.connection.wait([r for _, r, _ in running.values()])
                for index in [i for i, (_, r, _) in running.items() if r in ready]:
                    process, receiver, started = running.pop(index)
                    try:
                        result = receiver.recv()
                    except (EOFError, OSError, pickle.UnpicklingError):
                        process.join()
                        result = _crashed(cases[index], process.exitcode)
                    receiver.close()
                    process.join()
                    result.seconds = result.seconds or time.perf_counter() - started
                    yield index, result
        finally:
            for process, receiver, _ in running.values():
                with contextlib.suppress(Exception):
                    process.kill()
                    process.join(timeout=5)
                    receiver.close()


# -- Dask ------------------------------------------------------------------------------------------

def run_isolated(case: RegressionCase, runner: Runner) -> CaseResult:
    """Run one case in a process forked for it alone; a crash of that process is the result.

    This is the body of each Dask task: the Dask worker forks, waits for the pickled result on a
    pipe, and reports the exit code or signal when the case's process died without one. (Plain
    ``os.fork``: Dask workers are daemonic processes, which ``multiprocessing`` will not let
    have children.) Without ``os.fork`` (Windows) the case runs in the worker itself.
    """
    started = time.perf_counter()
    if not hasattr(os, "fork"):
        return call_runner(case, runner)
    preimport()
    read_fd, write_fd = os.pipe()
    parent_pid = os.getpid()
    with warnings.catch_warnings():  # "process is multi-threaded": the child only computes
        warnings.simplefilter("ignore", DeprecationWarning)
        pid = os.fork()
    if pid == 0:  # the case's process: compute, send, leave without any cleanup of the parent's
        status = 0
        try:
            os.close(read_fd)
            _die_with_parent(parent_pid)
            result = call_runner(case, runner)
            try:
                data = pickle.dumps(result, protocol=pickle.HIGHEST_PROTOCOL)
            except Exception:  # noqa: BLE001
                from linebackend.regression import CaseResult

                data = pickle.dumps(CaseResult(case, error="result not picklable:\n"
                                               + traceback.format_exc()))
            view = memoryview(data)
            while view:
                view = view[os.write(write_fd, view):]
        except BaseException:  # noqa: BLE001
            status = 70
        finally:
            os._exit(status)
    os.close(write_fd)
    chunks = []
    try:
        with os.fdopen(read_fd, "rb") as pipe:
            while chunk := pipe.read(1 << 16):
                chunks.append(chunk)
    finally:
        _, wait_status = os.waitpid(pid, 0)
    data = b"".join(chunks)
    if data:
        try:
            result = pickle.loads(data)
        except Exception:  # noqa: BLE001 - a torn answer is a crash of the case
            result = None
        if result is not None:
            return result
    result = _crashed(case, os.waitstatus_to_exitcode(wait_status), where="case process")
    result.seconds = time.perf_counter() - started
    return result


def parse_scheduler(scheduler: str) -> tuple[str, int | None]:
    """``local`` / ``local:N`` → ``("local", N or None)``; anything else is an address.

    Addresses: ``tcp://host:8786``, ``host:8786``, or a scheduler file ``*.json`` (as written
    by ``dask scheduler --scheduler-file``).
    """
    text = scheduler.strip()
    if text == "local":
        return "local", None
    if text.startswith("local:"):
        try:
            workers = int(text.split(":", 1)[1])
        except ValueError:
            workers = 0
        if workers < 1:
            raise LineBackendError(f"--scheduler {scheduler!r}: local:N needs a worker count "
                                   "N ≥ 1")
        return "local", workers
    if not text:
        raise LineBackendError("--scheduler: empty address")
    return text, None


def _import_distributed():
    try:
        import distributed
    except ImportError as exc:
        raise LineBackendError(f"--executor dask needs dask.distributed, which is not installed: "
                               f"{DASK_INSTALL_HINT}") from exc
    return distributed


class DaskExecutor:
    """Cases as tasks of a ``dask.distributed`` cluster, each forked inside its Dask worker.

    ``scheduler`` is ``local`` (a ``LocalCluster`` with one single-threaded worker process per
    core), ``local:N`` (N workers), a scheduler address (``tcp://host:8786``) or a scheduler
    file (``*.json``). The workers need linebackend installed (the same version as the client).
    """

    name = "dask"

    def __init__(self, scheduler: str = "local", connect_timeout_s: float = 30.0) -> None:
        self.scheduler = scheduler
        address, workers = parse_scheduler(scheduler)
        distributed = _import_distributed()
        self._distributed = distributed
        self.cluster = None
        try:
            if address == "local":
                import dask

                workers = workers or os.cpu_count() or 1
                # a worker that dies marks its task failed at once (no retry on another
                # worker); one task per worker thread; no background work that competes with
                # the cases for the cores (LOCAL_CLUSTER_CONFIG)
                with dask.config.set({"distributed.scheduler.allowed-failures": 0,
                                      "distributed.scheduler.worker-saturation": 1.0,
                                      **LOCAL_CLUSTER_CONFIG}):
                    self.cluster = distributed.LocalCluster(
                        n_workers=workers, threads_per_worker=1, processes=True,
                        dashboard_address="127.0.0.1:0", silence_logs=40, memory_limit=0)
                self.client = distributed.Client(self.cluster)
            elif address.endswith(".json"):
                self.client = distributed.Client(scheduler_file=address,
                                                 timeout=f"{connect_timeout_s}s")
            else:
                self.client = distributed.Client(address, timeout=f"{connect_timeout_s}s")
        except (OSError, TimeoutError) as exc:
            self.close()
            raise LineBackendError(f"--scheduler {scheduler}: cannot reach the Dask scheduler "
                                   f"({exc})") from exc

    def __enter__(self) -> DaskExecutor:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def close(self) -> None:
        """Close the client and, for ``local``, the cluster this executor started."""
        client = getattr(self, "client", None)
        if client is not None:
            with contextlib.suppress(Exception):
                client.close()
        if self.cluster is not None:
            with contextlib.suppress(Exception):
                self.cluster.close()
            self.cluster = None

    def describe(self) -> str:
        """One line for logs: the scheduler and its workers."""
        try:
            try:
                info = self.client.scheduler_info(n_workers=-1)  # newer: a sample unless -1
            except TypeError:
                info = self.client.scheduler_info()
            workers = info.get("workers", {})
        except Exception:  # noqa: BLE001 - only for the log line
            workers = {}
        threads = sum(w.get("nthreads", 1) for w in workers.values())
        where = "local cluster" if self.cluster is not None else self.scheduler
        return f"dask executor ({where}): {len(workers)} workers, {threads} threads"

    def _capacity(self) -> int:
        try:
            return max(1, sum(self.client.nthreads().values()))
        except Exception:  # noqa: BLE001 - no answer: keep one task in flight
            return 1

    def as_completed(self, cases: Sequence[RegressionCase],
                     runner: Runner) -> Iterator[tuple[int, CaseResult]]:
        """Yield ``(index, result)`` as tasks finish; closing early cancels what is in flight.

        At most as many tasks are in flight as the cluster has worker threads (asked again as
        each task finishes, so a cluster that grows is used): none waits on a worker behind
        another, so a worker that dies takes only the task it was running with it.
        """
        from linebackend.regression import CaseResult

        distributed = self._distributed
        run_id = uuid.uuid4().hex[:8]
        pending = list(enumerate(cases))
        pending.reverse()
        in_flight: dict[str, tuple[int, Any]] = {}
        finished = distributed.as_completed()

        def submit(limit: int) -> None:
            while pending and len(in_flight) < limit:
                index, case = pending.pop()
                future = self.client.submit(run_isolated, case, runner, pure=False, retries=0,
                                            key=f"linebackend-case-{run_id}-{index}")
                in_flight[future.key] = (index, future)
                finished.add(future)

        try:
            submit(self._capacity())
            for future in finished:
                index, _ = in_flight.pop(future.key)
                try:
                    result = future.result()
                except Exception as exc:  # noqa: BLE001 - KilledWorker, lost data, ...
                    reason = ("the Dask worker running this case died"
                              if isinstance(exc, distributed.KilledWorker)
                              else "the Dask task failed")
                    result = CaseResult(cases[index],
                                        error=f"{reason} ({type(exc).__name__}: {exc})")
                future.release()
                submit(self._capacity())
                yield index, result
        finally:
            if in_flight:
                with contextlib.suppress(Exception):
                    self.client.cancel([f for _, f in in_flight.values()], force=True)


def make_executor(kind: str = "local", scheduler: str | None = None,
                  jobs: int = 1) -> LocalExecutor | DaskExecutor:
    """Build the executor the command line asked for (``--executor``, ``--scheduler``)."""
    if kind == "local":
        if scheduler is not None:
            raise LineBackendError("--scheduler needs --executor dask")
        return LocalExecutor(jobs)
    if kind == "dask":
        return DaskExecutor(scheduler or "local")
    raise LineBackendError(f"unknown executor {kind!r}; known: {', '.join(EXECUTORS)}")


def add_executor_arguments(parser) -> None:
    """Add ``--executor``, ``--scheduler`` and ``--jobs`` to an argparse parser."""
    parser.add_argument("--executor", choices=EXECUTORS, default="local",
                        help="local: forked worker processes on this machine (default); "
                             "dask: tasks on a dask.distributed cluster "
                             "(needs linebackend[distributed])")
    parser.add_argument("--scheduler", metavar="ADDRESS|local[:N]",
                        help="with --executor dask: a scheduler address (tcp://host:8786), a "
                             "scheduler file (*.json), or local[:N] for a LocalCluster of N "
                             "single-threaded workers on this machine (default: local, one "
                             "worker per core)")
    parser.add_argument("--jobs", type=int, default=1,
                        help="with --executor local: worker processes (default 1)")
