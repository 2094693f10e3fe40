"""Jobs mapped over worker processes, here or on a Dask cluster, their results yielded as they finish.

One abstraction for ``wmr campaign run`` and ``wmr tune``: :func:`open_executor` gives

* :class:`SerialExecutor` (one job: in this process, no pickling),
* :class:`LocalExecutor` (``jobs`` worker processes on this machine, started with *spawn*, so a
  worker never inherits the parent's threads or locks), or
* :class:`DaskExecutor` (the workers of an existing Dask ``distributed`` scheduler; its scheduler
  reruns the tasks of a worker that dies).

Each job is ``(key, argument)``; :meth:`Executor.imap_unordered` calls a picklable function of
one argument on every job and yields ``(key, result)`` in the order the jobs finish. A job that
raises stops the map: :class:`JobError` names its key and carries the exception, and the jobs not
yet finished are cancelled. Closing the iterator early (Ctrl-C in the caller, an error while
handling a result) cancels them too: pending jobs never start, and jobs running in local worker
processes are interrupted (they see KeyboardInterrupt, so their ``finally`` blocks and context
managers clean up). A Dask worker cannot be interrupted: its running task ends on its own and
its result is dropped.

Local workers ignore SIGINT between jobs (Ctrl-C in a terminal reaches the whole process group;
the parent decides what stops); during a job SIGINT raises KeyboardInterrupt in the job.
"""

from __future__ import annotations

import asyncio
import concurrent.futures as cf
import contextlib
import itertools
import os
import signal
import uuid
from collections.abc import Callable, Generator, Iterable, Iterator
from typing import Any, NoReturn

from wmr.errors import ConfigError

#: A job: its key (a run's name, an index) and the function's one argument.
Job = tuple[Any, Any]
#: What a map yields: ``(key, result)`` per job, as each finishes (close it to cancel the rest).
Results = Generator[tuple[Any, Any], None, None]

#: Seconds to wait for a Dask scheduler to answer before giving up on its address.
CONNECT_TIMEOUT_S = 5.0


def default_jobs() -> int:
    """The cores this process may run on (its CPU affinity; what ``--jobs`` defaults to)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


class JobError(Exception):
    """A job raised ``error``; ``key`` says which job."""

    def __init__(self, key: Any, error: BaseException) -> None:
        super().__init__(f"job {key}: {type(error).__name__}: {error}")
        self.key = key
        self.error = error

    def reraise(self, what: str) -> NoReturn:
        """Raise the job's own exception, naming ``what`` (e.g. ``campaign run circle_dob``).

        A ConfigError becomes ConfigError(``what: message``) (the command line prints one line);
        any other exception keeps its type and its worker's traceback, with a note naming ``what``.
        """
        if isinstance(self.error, ConfigError):
            raise ConfigError(f"{what}: {self.error}") from None
        self.error.add_note(f"(in {what})")
        raise self.error from self.error.__cause__


class Executor:
    """Maps a function over jobs; a context manager that shuts its workers down on exit."""

    #: Workers the jobs may run on at once (a cluster's count when it was connected).
    workers: int = 1
    #: What runs the jobs, for a log line ("2 local processes", "the Dask scheduler at ...").
    where: str = "this process"

    def imap_unordered(self, fn: Callable[[Any], Any], jobs: Iterable[Job]) -> Results:
        """``(key, fn(argument))`` for every job as each finishes; JobError for a job that raised."""
        raise NotImplementedError

    def close(self) -> None:
        """Release the workers (pending jobs of an abandoned map are already cancelled)."""

    def __enter__(self) -> Executor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class SerialExecutor(Executor):
    """Every job in this process, one after the other, in the order given."""

    def imap_unordered(self, fn: Callable[[Any], Any], jobs: Iterable[Job]) -> Results:
        for key, arg in jobs:
            try:
                value = fn(arg)
            except Exception as exc:
                raise JobError(key, exc) from exc
            yield key, value


# --- local worker processes ---------------------------------------------------------------------


class _WorkerState:
    stop: Any = None  #: the parent's "stop" event (a multiprocessing Event)
    in_job = False
    exiting = False


_worker = _WorkerState()


def _worker_init(stop: Any) -> None:
    _worker.stop = stop
    signal.signal(signal.SIGINT, _worker_signal)
    signal.signal(signal.SIGTERM, _worker_signal)


def _worker_signal(signum: int, frame: Any) -> None:
    """SIGINT interrupts a running job, and is ignored between jobs; SIGTERM also ends the worker."""
    if signum == signal.SIGTERM:
        _worker.exiting = True
    if _worker.in_job:
        raise KeyboardInterrupt
    if _worker.exiting:
        raise SystemExit(128 + signum)


def _worker_call(fn: Callable[[Any], Any], arg: Any) -> Any:
    _worker.in_job = True  # before looking at the event: a stop set after this is a signal away
    try:
        if _worker.stop is not None and _worker.stop.is_set():
            raise KeyboardInterrupt  # cancelled after it was queued to this worker
        return fn(arg)
    finally:
        _worker.in_job = False
        if _worker.exiting:  # SIGTERM during the job: cleaned up, now gone
            os._exit(128 + signal.SIGTERM)


class LocalExecutor(Executor):
    """``workers`` processes on this machine (started as needed, kept for later maps)."""

    def __init__(self, workers: int) -> None:
        import multiprocessing

        if workers < 1:
            raise ConfigError(f"--jobs must be at least 1, got {workers}")
        ctx = multiprocessing.get_context("spawn")
        self.workers = workers
        self.where = f"{workers} local worker processes"
        self._stop = ctx.Event()
        self._pool = cf.ProcessPoolExecutor(workers, mp_context=ctx, initializer=_worker_init, initargs=(self._stop,))

    def imap_unordered(self, fn: Callable[[Any], Any], jobs: Iterable[Job]) -> Results:
        futures = {self._pool.submit(_worker_call, fn, arg): key for key, arg in jobs}
        try:
            for fut in cf.as_completed(futures):
                key = futures[fut]
                try:
                    value = fut.result()
                except KeyboardInterrupt:  # the job was interrupted (Ctrl-C reached the worker too)
                    raise KeyboardInterrupt from None
                except Exception as exc:
                    raise JobError(key, exc) from exc
                yield key, value
        finally:
            self._cancel(futures)

    def _cancel(self, futures: Iterable[cf.Future[Any]]) -> None:
        """Cancel what has not finished: queued jobs never start, running ones are interrupted."""
        left = [f for f in futures if not f.done()]
        if not left:
            return
        self._stop.set()
        for f in left:
            f.cancel()
        # The pool has no public way to reach its workers before Python 3.14: its process table.
        for proc in list((getattr(self._pool, "_processes", None) or {}).values()):
            with contextlib.suppress(OSError):
                os.kill(proc.pid, signal.SIGINT)  # between jobs a worker ignores it
        cf.wait(left)  # each interrupted job has cleaned up (and a job queued to a worker saw the event)
        self._stop.clear()

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)


# --- a Dask cluster -----------------------------------------------------------------------------


class DaskExecutor(Executor):
    """The workers of the Dask ``distributed`` scheduler at ``address`` (e.g. ``tcp://host:8786``).

    ConfigError naming the address (after ``source``: where it was given) if ``distributed`` is
    missing or no scheduler answers within ``timeout`` seconds. Results travel back to this
    process; workers need the same wmr-dob installed (the function and its argument are pickled
    by reference to their modules)."""

    def __init__(self, address: str, timeout: float = CONNECT_TIMEOUT_S, source: str = "--cluster") -> None:
        try:
            import distributed
        except ImportError:
            raise ConfigError(
                f"{source} {address}: Dask's distributed is not installed (pip install 'wmr-dob[cluster]')"
            ) from None
        self._distributed = distributed
        self.address = address
        security = distributed.Security()  # TLS settings from Dask's configuration, if any
        try:
            with _quiet_dask_logs():
                # A bare connection first: a Client that fails half-way complains again when collected.
                asyncio.run(_probe(address, timeout, security))
                self._client = distributed.Client(address, timeout=timeout, set_as_default=False, security=security)
        except Exception as exc:
            text = " ".join(str(exc).split())[:200] or type(exc).__name__
            if isinstance(exc, (OSError, TimeoutError)):
                reason = f"no Dask scheduler answered within {timeout:g} s: {text}"
            elif isinstance(exc, ValueError):
                reason = f"not a scheduler address like tcp://host:8786: {text}"
            else:
                reason = f"what answered does not speak Dask's protocol: {type(exc).__name__}"
            raise ConfigError(f"{source} {address}: cannot use it ({reason})") from None
        self.workers = sum(self._client.nthreads().values())
        self.where = f"the Dask scheduler at {address}"
        self._session = uuid.uuid4().hex[:8]  # keys of this client's tasks never meet another's
        self._count = itertools.count()

    def imap_unordered(self, fn: Callable[[Any], Any], jobs: Iterable[Job]) -> Results:
        from dask.base import tokenize

        futures: dict[Any, Any] = {}
        for key, arg in jobs:
            task_key = f"{key}-{tokenize(arg, self._session, next(self._count))}"
            futures[self._client.submit(fn, arg, key=task_key, pure=False)] = key
        try:
            for fut in self._distributed.as_completed(list(futures), loop=self._client.loop):
                key = futures[fut]
                try:
                    value = fut.result()
                except Exception as exc:
                    raise JobError(key, exc) from exc
                fut.release()  # the result is here: the worker can drop it
                yield key, value
        finally:
            left = [f for f in futures if not f.done()]
            if left:
                self._client.cancel(left)

    def close(self) -> None:
        with _quiet_dask_logs():
            self._client.close()


async def _probe(address: str, timeout: float, security: Any) -> None:
    """Connect to ``address`` and shake hands as Dask does (raises if nothing answers as Dask)."""
    from distributed.comm import connect

    comm = await connect(address, timeout=timeout, **security.get_connection_args("client"))
    await comm.close()


@contextlib.contextmanager
def _quiet_dask_logs() -> Iterator[None]:
    """Dask logs connection failures and closing comms itself; our message says what matters."""
    import logging

    loggers = [logging.getLogger(name) for name in ("distributed", "distributed.client", "distributed.comm")]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        for lg, level in zip(loggers, levels, strict=True):
            lg.setLevel(level)


def open_executor(jobs: int | None = None, cluster: str | None = None, source: str = "--cluster") -> Executor:
    """The Dask scheduler at ``cluster`` if given, else ``jobs`` local processes (default: every
    core this process may use; 1 runs in this process). ``source`` says where ``cluster`` came from."""
    if cluster:
        return DaskExecutor(cluster, source=source)
    n = default_jobs() if jobs is None else jobs
    if n < 1:
        raise ConfigError(f"--jobs must be at least 1, got {n}")
    return SerialExecutor() if n == 1 else LocalExecutor(n)
