"""Worker processes for batch and eval: started once, initialised once, failures reported.

``WorkerPool(workers, initializer, initargs)`` runs ``fn(item)`` over items and yields the
results as they complete:

* ``workers == 1`` runs everything in the calling process (no spawn cost, plain tracebacks
  while debugging); the initializer is called once, in this process;
* ``workers > 1`` spawns that many processes (``spawn``, never ``fork``: forking after torch's
  and OpenCV's thread pools exist can deadlock). Each one splits the cores with the others
  (``threads_per_worker``) and calls the initializer once, so a model it loads stays loaded
  for every item that worker runs.

Two failure modes of the standard pools are handled here, in one place: an initializer that
raises would make ``multiprocessing.Pool`` respawn workers forever (and ``ProcessPoolExecutor``
print a traceback); here its exception is kept and raised in the caller with the first result.
A worker that dies (killed, out of memory) raises ``VsmatchError`` instead of hanging.

``DaskPool(DaskTarget(...), initializer, initargs)`` is the same interface on a Dask
distributed cluster (``pip install 'vsmatch[dask]'``; docs/distributed.md): chunks of items
become Dask tasks; the initializer runs once per worker thread (a model it loads through a
per-process cache, such as ``pipeline.default_pruner``, is loaded once per worker process) and
its state is kept for every later task of the same pool; each task runs on one thread (OpenCV
and torch set to 1: a worker with ``--nthreads T`` runs T tasks at once). A task whose worker
dies is rerun by the scheduler; one that killed ``distributed.scheduler.allowed-failures``
workers is handed to ``on_lost``; a scheduler that goes away raises ``ClusterError``.
``open_pool`` picks one of the two, so callers do not know which runs them.
"""
from __future__ import annotations

import asyncio
import contextlib
import json
import os
import pickle
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, CancelledError, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from functools import partial
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

from vsmatch.errors import InputError, VsmatchError, as_known, one_line

T = TypeVar("T")
R = TypeVar("R")

_INIT_ERROR: BaseException | None = None
# What the pool's initializer returned in this process (``worker_state``).
_STATE: Any = None


def worker_state() -> Any:
    """The value the pool's initializer returned for the calling worker (None without one).

    Tasks reach their worker's loaded model, caches... through it; with ``workers == 1`` it is
    the calling process's, for the duration of the ``with`` block; on Dask, the calling
    worker thread's.
    """
    if getattr(_DASK_LOCAL, "active", False):
        return _DASK_LOCAL.state
    return _STATE


def threads_per_worker(workers: int) -> int:
    """Cores per worker so that ``workers`` processes do not oversubscribe the machine."""
    return max(1, (os.cpu_count() or 1) // max(1, workers))


def _set_threads(threads: int) -> None:
    # Environment first: torch / OpenMP read it when they are first imported in this process.
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = str(threads)
    import cv2

    cv2.setNumThreads(threads)
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(threads)


def _portable(exc: BaseException) -> BaseException:
    """An exception that survives pickling back to the parent with its message intact."""
    known = as_known(exc)
    if known is None:  # a bug: its type and message still reach the parent
        return RuntimeError(f"worker initialisation failed: {type(exc).__name__}: {one_line(exc)}")
    try:
        pickle.loads(pickle.dumps(known))
        return known
    except Exception:  # noqa: BLE001 - an error class with a custom __init__
        return VsmatchError(one_line(known))


def _worker_init(threads: int, initializer: Callable[..., Any] | None, initargs: tuple) -> None:
    global _INIT_ERROR, _STATE
    # Ctrl-C reaches the whole process group: the parent decides (WorkerPool.__exit__ stops
    # the workers), so a worker neither prints a KeyboardInterrupt traceback nor half-stops.
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _set_threads(threads)
    if initializer is None:
        return
    try:
        _STATE = initializer(*initargs)
    except Exception as exc:  # noqa: BLE001 - reported to the caller with the first result
        _INIT_ERROR = _portable(exc)


def _run_chunk(fn: Callable[[Any], Any], chunk: list) -> tuple[bool, Any]:
    if _INIT_ERROR is not None:
        return False, _INIT_ERROR
    return True, [fn(item) for item in chunk]


class WorkerPool:
    """``with WorkerPool(n, init, args) as pool: for r in pool.imap_unordered(fn, items): ...``

    ``init(*args)`` runs once per worker; its return value is that worker's ``worker_state()``.
    """

    def __init__(self, workers: int, initializer: Callable[..., Any] | None = None,
                 initargs: tuple = ()) -> None:
        if workers < 1:
            raise VsmatchError(f"--workers must be >= 1, got {workers}")
        self.workers = int(workers)
        self.initializer, self.initargs = initializer, tuple(initargs)
        self._executor: ProcessPoolExecutor | None = None

    def __enter__(self) -> "WorkerPool":
        global _STATE
        if self.workers == 1:
            if self.initializer is not None:
                _STATE = self.initializer(*self.initargs)
        else:
            import multiprocessing as mp

            self._executor = ProcessPoolExecutor(
                self.workers, mp_context=mp.get_context("spawn"), initializer=_worker_init,
                initargs=(threads_per_worker(self.workers), self.initializer, self.initargs),
            )
        return self

    def __exit__(self, *exc: object) -> None:
        global _STATE
        if self.workers == 1:
            _STATE = None  # in-process: drop the state (its caches, its model reference) now
        if self._executor is not None:
            if exc and exc[0] is not None:
                # An error or Ctrl-C: pending chunks are dropped and the running ones stopped
                # rather than waited for (a chunk is up to 8 pairs, seconds of work). Every
                # file a task writes is atomic, so a stopped one leaves only a hidden temp
                # file, which the next run removes; finished pairs are on disk already.
                for proc in list((getattr(self._executor, "_processes", None) or {}).values()):
                    with contextlib.suppress(Exception):
                        proc.terminate()
            self._executor.shutdown(wait=True, cancel_futures=True)
            self._executor = None

    @property
    def description(self) -> str:
        return "local"

    def imap_unordered(self, fn: Callable[[T], R], items: Iterable[T], chunksize: int = 1,
                       on_lost: Callable[[T, str], R] | None = None) -> Iterator[R]:
        """``fn(item)`` for every item, in completion order. ``fn`` must be picklable
        (a module-level function) when ``workers > 1``. ``on_lost`` is for the Dask pool's
        interface: here a dead worker stops the run (its siblings' work is lost with the pool)."""
        if self._executor is None:
            if self.workers > 1:
                raise VsmatchError("WorkerPool used outside its 'with' block")
            for item in items:
                yield fn(item)
            return
        items = list(items)
        chunksize = max(1, int(chunksize))
        chunks = [items[i:i + chunksize] for i in range(0, len(items), chunksize)]
        task = partial(_run_chunk, fn)
        # At most a few chunks in flight per worker: memory stays flat for long runs and a
        # broken pool is noticed quickly.
        pending: set[Future] = set()
        it = iter(chunks)
        limit = 2 * self.workers
        try:
            while True:
                while len(pending) < limit:
                    chunk = next(it, None)
                    if chunk is None:
                        break
                    pending.add(self._executor.submit(task, chunk))
                if not pending:
                    return
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    ok, value = fut.result()
                    if not ok:
                        raise value
                    yield from value
        except BrokenProcessPool:
            raise VsmatchError(
                "a worker process died (killed, or out of memory?); rerun to resume, "
                "perhaps with fewer --workers"
            ) from None


# ============================================================================ Dask


class ClusterError(VsmatchError):
    """The Dask cluster failed during a run (its scheduler went away); exit code 1."""


# Protocols a Dask scheduler listens on that a driver on another machine can reach.
DASK_PROTOCOLS = ("tcp", "tls", "ws", "wss", "ucx")
DASK_DEFAULT_PORT = 8786  # distributed's default scheduler port (an address without one)
# How long the start of a run waits for the scheduler's port to answer: a wrong or stale
# address is then one line in about this long, instead of Dask's 30 s connect timeout.
DASK_PROBE_SECONDS = 2.0


def _check_address(address: str, where: str) -> tuple[str, int]:
    """(host, port) of a scheduler address; InputError naming ``where`` when it is none."""
    from urllib.parse import urlsplit

    text = address.strip()
    url = urlsplit(text if "://" in text else f"tcp://{text}")
    hint = "a Dask scheduler address looks like tcp://HOST:8786"
    if url.scheme not in DASK_PROTOCOLS:
        extra = " (http:// is the dashboard's, not the scheduler's)" if url.scheme in ("http", "https") else ""
        raise InputError(f"{where}: {address!r} is not a Dask scheduler address: protocol "
                         f"{url.scheme!r} is none of {', '.join(DASK_PROTOCOLS)}{extra}; {hint}")
    try:
        port = url.port or DASK_DEFAULT_PORT
    except ValueError:
        port = None
    if not url.hostname or port is None or url.path not in ("", "/"):
        raise InputError(f"{where}: {address!r} is not a Dask scheduler address; {hint}")
    return url.hostname, port


def _read_scheduler_file(path: Path) -> str:
    """The ``address`` of a scheduler file (the JSON ``dask scheduler --scheduler-file`` writes);
    InputError naming the file and what it lacks."""
    started = "(written by `dask scheduler --scheduler-file FILE` when the scheduler starts)"
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(f"Dask scheduler file not found: {path}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read the Dask scheduler file {path}: {one_line(exc)}") from None
    if not text.strip():
        raise InputError(f"Dask scheduler file {path} is empty: it has no scheduler address "
                         f"{started}")
    try:
        doc = json.loads(text)
    except ValueError as exc:
        raise InputError(f"Dask scheduler file {path} is not JSON ({one_line(exc)}); it should "
                         f"hold the scheduler's address {started}") from None
    address = doc.get("address") if isinstance(doc, dict) else None
    if not isinstance(address, str) or not address.strip():
        raise InputError(f'Dask scheduler file {path} has no "address" (the scheduler\'s, e.g. '
                         f'"tcp://HOST:8786") {started}')
    return address.strip()


@dataclass(frozen=True)
class DaskTarget:
    """Which Dask scheduler to use: an address (``tcp://host:8786``) or a scheduler file.

    From ``from_options`` both are set for a scheduler file: its path and the address read
    from it (the client connects to that address; messages name both).
    """

    address: str | None = None
    scheduler_file: str | None = None

    @classmethod
    def from_options(cls, address: str | None,
                     scheduler_file: str | os.PathLike | None) -> "DaskTarget | None":
        """The target of ``--dask`` / ``--dask-scheduler-file``, or None for neither; checked
        without contacting anything (InputError: one line naming the file and what it lacks)."""
        if address and scheduler_file:
            raise InputError("give either --dask ADDRESS or --dask-scheduler-file FILE, not both")
        if scheduler_file:
            path = Path(scheduler_file)
            found = _read_scheduler_file(path)
            _check_address(found, f"Dask scheduler file {path}")
            return cls(address=found, scheduler_file=os.path.abspath(path))
        if address:
            _check_address(address, "--dask")
            return cls(address=str(address).strip())
        return None

    def probe(self, timeout: float = DASK_PROBE_SECONDS) -> None:
        """InputError when nothing answers at the scheduler's port within ``timeout`` seconds
        (a TCP connect; ucx is not probed); a run checks this before it creates anything."""
        import socket

        if self.address is None:
            return
        scheme = self.address.split("://", 1)[0] if "://" in self.address else "tcp"
        if scheme == "ucx":
            return
        host, port = _check_address(self.address, str(self))
        try:
            socket.create_connection((host, port), timeout=timeout).close()
        except OSError as exc:
            why = (f"no answer in {timeout:g} s" if isinstance(exc, TimeoutError)
                   else (exc.strerror or one_line(exc)).lower())
            hint = "is the scheduler running, or is the file stale?" if self.scheduler_file \
                else "is the scheduler running?"
            raise InputError(f"cannot reach the Dask scheduler at {self}: {why}; {hint}") from None

    def __str__(self) -> str:
        if self.scheduler_file and self.address:
            return f"{self.address} (from the scheduler file {self.scheduler_file})"
        return self.address or f"the address in the scheduler file {self.scheduler_file}"


# Per worker thread of a Dask worker process: the pool token its state was made for, the
# state, and whether a pool task is running (worker_state()).
_DASK_LOCAL = threading.local()
# One initializer at a time per process: a model the first thread loads is then found in the
# process's cache by the others instead of being loaded by each.
_DASK_INIT_LOCK = threading.Lock()


def _dask_chunk(token: str, initializer: Callable[..., Any] | None, initargs: tuple,
                fn: Callable[[Any], Any], chunk: list) -> tuple[bool, Any]:
    """One Dask task: ``fn`` over a chunk on this thread's state (made on first use)."""
    local = _DASK_LOCAL
    if getattr(local, "token", None) != token:
        with _DASK_INIT_LOCK:
            local.token = local.state = None  # an earlier pool's state is dropped
            _set_threads(1)
            try:
                state = initializer(*initargs) if initializer is not None else None
            except Exception as exc:  # noqa: BLE001 - raised in the driver
                return False, _portable(exc)
            _set_threads(1)  # again: the initializer may have imported torch
            local.token, local.state = token, state
    local.active = True
    try:
        return True, [fn(item) for item in chunk]
    finally:
        local.active = False


def _quiet_loggers(names: Iterable[str]) -> contextlib.ExitStack:
    """Raise these loggers' (and their existing children's) levels to CRITICAL until the
    returned stack is closed."""
    import logging

    stack = contextlib.ExitStack()
    prefixes = tuple(names)
    known = [n for n in logging.root.manager.loggerDict if n.split(".")[0] in prefixes]
    for name in dict.fromkeys([*prefixes, *known]):  # children too: dask sets their levels
        logger = logging.getLogger(name)
        stack.callback(logger.setLevel, logger.level)
        logger.setLevel(logging.CRITICAL)
    return stack


class DaskPool:
    """``WorkerPool``'s interface on a Dask distributed cluster (see the module docstring).

    ``workers`` is the cluster's task slots (threads of all workers) when the pool opened.
    """

    #: Reruns of a task that raised (an OSError of a busy shared filesystem, say); a task whose
    #: worker died is rerun by the scheduler itself (distributed.scheduler.allowed-failures).
    RETRIES = 2

    def __init__(self, target: DaskTarget, initializer: Callable[..., Any] | None = None,
                 initargs: tuple = ()) -> None:
        self.target = target
        self.initializer, self.initargs = initializer, tuple(initargs)
        self.client = None
        self.workers = 1
        self.address = str(target)
        self._token = uuid.uuid4().hex  # this pool's state on the workers
        self._slots_at = 0.0

    def __enter__(self) -> "DaskPool":
        try:
            from distributed import Client
        except ImportError:
            raise InputError("--dask needs Dask: pip install 'vsmatch[dask]'") from None
        # distributed logs a lost connection as tracebacks on stderr; the run reports it in
        # one line (ClusterError) instead, so its loggers are quiet while the pool is open.
        self._quiet = _quiet_loggers(("distributed", "tornado", "asyncio"))
        try:
            if self.target.address is not None:  # (a scheduler file's address is read already)
                self.client = Client(self.target.address, set_as_default=False)
            else:
                self.client = Client(scheduler_file=self.target.scheduler_file,
                                     set_as_default=False)
        except (OSError, TimeoutError, ValueError) as exc:
            self._quiet.close()
            raise InputError(f"cannot reach the Dask scheduler at {self.target}: "
                             f"{one_line(exc)}") from None
        self.address = self.client.scheduler.address
        self.workers = self._slots() or 1
        return self

    def __exit__(self, *exc: object) -> None:
        if self.client is not None:
            with contextlib.suppress(Exception):  # a scheduler that is gone cannot be told
                self.client.close(timeout=10)
            self.client = None
            self._quiet.close()

    @property
    def description(self) -> str:
        return f"dask {self.address}"

    def _slots(self) -> int:
        """Task slots (threads) of the cluster now; asked at most every 5 s (workers come and
        go: an adaptive cluster, a killed worker)."""
        now = time.monotonic()
        if now - self._slots_at > 5.0:
            self._nslots = sum(self.client.nthreads().values())
            self._slots_at = now
        return self._nslots

    def _scheduler_lost(self) -> bool:
        """Whether the scheduler is gone. The client notices a closed connection only after a
        heartbeat, so a comm error it raised first (CommClosedError from a gather, say) is
        checked with a direct call to the scheduler."""
        if self.client is None or self.client.status != "running":
            return True
        try:
            self.client.sync(self.client.scheduler.identity, callback_timeout=10)
        except Exception:  # noqa: BLE001 - any failure to answer is a lost scheduler here
            return True
        return False

    def _lost_scheduler(self) -> ClusterError:
        return ClusterError(f"lost the Dask scheduler at {self.address}; the output folder is "
                            "resumable: rerun when the scheduler is back")

    def imap_unordered(self, fn: Callable[[T], R], items: Iterable[T], chunksize: int = 1,
                       on_lost: Callable[[T, str], R] | None = None) -> Iterator[R]:
        """``fn(item)`` for every item, in completion order, as Dask tasks of ``chunksize``
        items. A chunk whose task killed too many workers gives ``on_lost(item, reason)`` for
        each of its items (without ``on_lost``: ClusterError)."""
        from distributed import KilledWorker, as_completed

        if self.client is None:
            raise VsmatchError("DaskPool used outside its 'with' block")
        items = list(items)
        chunksize = max(1, int(chunksize))
        chunks = iter([items[i:i + chunksize] for i in range(0, len(items), chunksize)])
        name = getattr(fn, "__name__", "task")
        in_flight: dict[Any, list] = {}
        done_iter = as_completed(loop=self.client.loop)

        def submit_more() -> None:
            # Two chunks per task slot in flight, as the local pool: the scheduler always has
            # the next one ready, and the driver's memory stays flat for long runs.
            limit = max(4, 2 * self._slots())
            while len(in_flight) < limit:
                chunk = next(chunks, None)
                if chunk is None:
                    return
                fut = self.client.submit(_dask_chunk, self._token, self.initializer,
                                         self.initargs, fn, chunk, pure=False,
                                         retries=self.RETRIES,
                                         key=f"vsmatch-{name}-{uuid.uuid4().hex}")
                in_flight[fut] = chunk
                done_iter.add(fut)

        try:
            submit_more()
            for fut in done_iter:
                chunk = in_flight.pop(fut)
                if fut.status == "cancelled":  # the client lost its scheduler, gave up its futures
                    raise self._lost_scheduler()
                try:
                    ok, value = fut.result()  # a task's own exception is raised here, as locally
                except KilledWorker as exc:
                    reason = (f"lost: every Dask worker that ran it died (a crash or out of "
                              f"memory?); rerun to retry ({one_line(exc)})")
                    if on_lost is None:
                        raise ClusterError(reason) from None
                    yield from (on_lost(item, reason) for item in chunk)
                else:
                    if not ok:
                        raise value
                    yield from value
                submit_more()
        except (CancelledError, asyncio.CancelledError, OSError, TimeoutError):
            if self._scheduler_lost():
                raise self._lost_scheduler() from None
            raise
        finally:
            if in_flight and self.client is not None and self.client.status == "running":
                with contextlib.suppress(Exception):
                    self.client.cancel(list(in_flight))


def open_pool(workers: int, initializer: Callable[..., Any] | None = None, initargs: tuple = (),
              dask: DaskTarget | None = None) -> "WorkerPool | DaskPool":
    """The local ``WorkerPool`` of ``workers`` processes, or a ``DaskPool`` on ``dask``."""
    if dask is not None:
        return DaskPool(dask, initializer, initargs)
    return WorkerPool(workers, initializer, initargs)
