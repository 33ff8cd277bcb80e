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
"""
from __future__ import annotations

import contextlib
import os
import pickle
import sys
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from functools import partial
from typing import Any, TypeVar

from vsmatch.errors import VsmatchError, as_known, one_line

T = TypeVar("T")
R = TypeVar("R")

_INIT_ERROR: BaseException | None = None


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


@contextlib.contextmanager
def fixed_torch_threads(threads: int) -> Iterator[None]:
    """torch intra-op threads set to ``threads`` inside, restored after; a no-op while torch is
    not imported (classic methods, the onnx backend).  The network's float32 reductions change
    in the last digits with the thread count, enough to change a robust estimator's choice, so
    batch and eval fix it to keep results independent of the number of workers."""
    torch = sys.modules.get("torch")
    if torch is None:
        yield
        return
    restore = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(restore)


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
    global _INIT_ERROR
    _set_threads(threads)
    if initializer is None:
        return
    try:
        initializer(*initargs)
    except Exception as exc:  # noqa: BLE001 - reported to the caller with the first result
        _INIT_ERROR = _portable(exc)


def _run_chunk(fn: Callable[[Any], Any], chunk: list) -> tuple[bool, Any]:
    if _INIT_ERROR is not None:
        return False, _INIT_ERROR
    return True, [fn(item) for item in chunk]


class WorkerPool:
    """``with WorkerPool(n, init, args) as pool: for r in pool.imap_unordered(fn, items): ...``"""

    def __init__(self, workers: int, initializer: Callable[..., Any] | None = None,
                 initargs: tuple = ()) -> None:
        if workers < 1:
            raise VsmatchError(f"--workers must be >= 1, got {workers}")
        self.workers = int(workers)
        self.initializer, self.initargs = initializer, tuple(initargs)
        self._executor: ProcessPoolExecutor | None = None

    def __enter__(self) -> "WorkerPool":
        if self.workers == 1:
            if self.initializer is not None:
                self.initializer(*self.initargs)
        else:
            import multiprocessing as mp

            self._executor = ProcessPoolExecutor(
                self.workers, mp_context=mp.get_context("spawn"), initializer=_worker_init,
                initargs=(threads_per_worker(self.workers), self.initializer, self.initargs),
            )
        return self

    def __exit__(self, *exc: object) -> None:
        if self._executor is not None:
            # On an error or Ctrl-C, pending chunks are dropped rather than waited for.
            self._executor.shutdown(wait=True, cancel_futures=True)
            self._executor = None

    def imap_unordered(self, fn: Callable[[T], R], items: Iterable[T],
                       chunksize: int = 1) -> Iterator[R]:
        """``fn(item)`` for every item, in completion order. ``fn`` must be picklable
        (a module-level function) when ``workers > 1``."""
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
