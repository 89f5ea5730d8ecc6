"""Executors: where the independent jobs of a stage run (DESIGN.md: "the executor seam").

One small seam, ``Executor.map(fn, items) -> results in item order`` (and ``submit`` for one job
whose outputs stay where they were made until read), with two implementations:

- ``LocalExecutor`` runs ``fn`` on each item in this process, one after another (the default,
  and the plain reference path: the result of a stage never depends on which executor ran it).
  A stage whose jobs spend their time in native code that releases the GIL and keep no shared
  state (OpenCV's SIFT) says so with ``map(..., threaded=True)``: the local executor then runs
  them on a pool of its ``threads`` (one per CPU this process may use), results still in item
  order. COLMAP extracts features on every core the same way. On the 2-core CI machine OpenCV's
  own two threads on one image at a time take 1.47 s for tum_fr3's 17 images at 640 px, two
  threads of one image each 0.75 s (the frontend stage of a run: 1.96 -> 1.5 s).
- ``RayExecutor`` submits the items as Ray tasks, in batches of several items per task (Ray's
  cost per task is a few milliseconds; a batch keeps it a small fraction of the work), streams
  the results back in completion order (``ray.wait``) and assembles them in item order. Each
  finished batch calls ``on_done(number of items)``, so a progress bar advances as tasks finish.

Stages never know which executor runs them: they call ``share`` once per large input (an image,
one image's features) and pass the handles inside the items; ``Shared.get()`` returns the value
in whichever process runs the item (with Ray: one ``ray.put`` into the object store, read
zero-copy by every task on the node, never pickled again per task).

Rules for ``fn`` and the items: ``fn`` is a module-level function (or a ``functools.partial`` of
one) and a pure function of its item: any sampling is seeded from the item (per window, per
pair), never from process state, so both executors give bit-identical results.

``submit(fn, item, returns=k)`` starts one job and gives a handle per output (``fn`` returns a
k-tuple when k > 1): ``handle.get()`` in the driver waits for that output; a handle passed inside
another job's item is read by that job in its own process (with Ray: from the object store, never
through the driver). A stage uses it for chained jobs whose intermediate data is large (the
learned frontend's per-window features, read by the window's matching job).

Faults: a task whose worker process dies is resubmitted by Ray (``max_retries``); an exception
raised by ``fn`` is not retried and surfaces as ``TaskError`` naming the item (``describe``:
e.g. the window and its image names). ``LocalExecutor`` re-raises the original exception with
the same description added as a note.

Ray is an optional dependency (``pip install glob3r-ns[ray]``): this module imports it only when
a ``RayExecutor`` is made.
"""

from __future__ import annotations

import logging
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Literal, Protocol

__all__ = [
    "Executor",
    "ExecutorStats",
    "ExecutorUnavailable",
    "LocalExecutor",
    "RayExecutor",
    "Ready",
    "Shared",
    "TaskError",
    "make_executor",
]

logger = logging.getLogger(__name__)

RAY_MISSING = (
    "--executor ray needs the Ray package, which is not installed: pip install 'glob3r-ns[ray]' "
    "(or pip install 'ray>=2.9'), or run with --executor local"
)


class TaskError(RuntimeError):
    """A job of a stage failed; the message names the job (window, image names) and the cause."""


class ExecutorUnavailable(RuntimeError):
    """The executor asked for cannot be used here (Ray not installed); the message says what to do."""


class Shared(Protocol):
    """A handle to a value shared by many jobs (``Executor.share``) or made by one (``submit``).

    key: a text that names the value, the same in every process (for per-process caches)."""

    @property
    def key(self) -> str: ...

    def get(self) -> Any: ...


@dataclass(frozen=True)
class Ready:
    """A handle to a value that is already here (the local executor's ``share`` and ``submit``)."""

    value: Any

    @property
    def key(self) -> str:
        return f"local-{id(self.value)}"

    def get(self) -> Any:
        return self.value


@dataclass
class ExecutorStats:
    """What an executor ran: ``tasks`` (Ray tasks or, locally, items), ``items``, ``task_seconds``
    (time spent inside ``fn``, summed over tasks), ``map_seconds`` (wall time of the ``map``
    calls, as seen by the caller)."""

    tasks: int = 0
    items: int = 0
    task_seconds: float = 0.0
    map_seconds: float = 0.0


class Executor(Protocol):
    """Runs the independent jobs of a stage (module docstring)."""

    stats: ExecutorStats

    def share(self, value: Any) -> Shared:
        """A handle to ``value`` that items can carry (stored once, read by every job)."""
        ...

    def map(
        self,
        fn: Callable[[Any], Any],
        items: Sequence[Any],
        *,
        describe: Callable[[Any], str] | None = None,
        on_done: Callable[[int], None] | None = None,
        gpu: bool = False,
        batch: int | None = None,
        threaded: bool = False,
    ) -> list[Any]:
        """``[fn(item) for item in items]``, in item order.

        describe: item -> text naming it in errors. on_done(k): k more items finished.
        gpu: the jobs want a GPU (Ray: one GPU per task when the cluster has GPUs).
        batch: items per task (None: the executor's choice).
        threaded: ``fn`` is thread-safe and spends its time with the GIL released (native code):
        a local executor may run the items on threads (Ray: no change, tasks are processes)."""
        ...

    def submit(
        self,
        fn: Callable[[Any], Any],
        item: Any,
        *,
        describe: Callable[[Any], str] | None = None,
        gpu: bool = False,
        returns: int = 1,
    ) -> list[Shared]:
        """Start ``fn(item)``; one handle per output (``fn`` returns a ``returns``-tuple when
        ``returns`` > 1). Errors surface when an output is read, naming the job."""
        ...

    def close(self) -> None: ...


def _run_noted(fn: Callable[[Any], Any], item: Any, describe: Callable[[Any], str] | None) -> Any:
    """``fn(item)``; an exception gets a note naming the item (``describe``)."""
    try:
        return fn(item)
    except Exception as exc:
        exc.add_note(f"while running {_describe(describe, item)}")
        raise


def _describe(describe: Callable[[Any], str] | None, item: Any) -> str:
    if describe is None:
        return "a job"
    try:
        return describe(item)
    except Exception:  # noqa: BLE001 (never hide the real error behind a failing description)
        return "a job"


class LocalExecutor:
    """Every item in this process, in order (the reference path); ``threaded`` maps on ``threads``
    threads (module docstring)."""

    kind = "local"

    def __init__(self, threads: int = 1) -> None:
        if threads < 1:
            raise ValueError(f"threads must be at least 1, not {threads}")
        self.stats = ExecutorStats()
        self.threads = int(threads)

    def share(self, value: Any) -> Shared:
        return Ready(value)

    def map(
        self, fn, items, *, describe=None, on_done=None, gpu=False, batch=None, threaded=False
    ) -> list[Any]:
        t0 = time.perf_counter()
        items = list(items)
        if threaded and self.threads > 1 and len(items) > 1:
            out = self._map_threads(fn, items, describe, on_done)
        else:
            out = []
            for item in items:
                out.append(_run_noted(fn, item, describe))
                if on_done is not None:
                    on_done(1)
        dt = time.perf_counter() - t0
        self.stats.tasks += len(out)
        self.stats.items += len(out)
        self.stats.task_seconds += dt
        self.stats.map_seconds += dt
        return out

    def _map_threads(self, fn, items: list, describe, on_done) -> list[Any]:
        """``map`` on a pool of ``threads`` threads: results in item order, the first failure (in
        item order) raised with its note; on any exception (Ctrl-C included) the items not
        started are cancelled and the running ones (one job each) finish before it propagates."""
        from concurrent.futures import ThreadPoolExecutor

        pool = ThreadPoolExecutor(min(self.threads, len(items)), thread_name_prefix="glob3r-local")
        try:
            futures = [pool.submit(_run_noted, fn, item, describe) for item in items]
            out = []
            for future in futures:
                out.append(future.result())
                if on_done is not None:
                    on_done(1)
            return out
        finally:
            pool.shutdown(wait=True, cancel_futures=True)

    def submit(self, fn, item, *, describe=None, gpu=False, returns=1) -> list[Shared]:
        (out,) = self.map(fn, [item], describe=describe)  # run now: the reference path
        return [Ready(out)] if returns == 1 else [Ready(v) for v in _outputs(out, returns)]

    def close(self) -> None:
        pass


def _outputs(out: Any, returns: int) -> tuple:
    if not isinstance(out, tuple) or len(out) != returns:
        raise TypeError(f"a job submitted with returns={returns} must return a {returns}-tuple")
    return out


def _run_batch(fn, items: list, names: list[str]) -> tuple[list, float]:
    """Body of one Ray task: ``fn`` on each item; (results, seconds inside ``fn``)."""
    t0 = time.perf_counter()
    out = []
    for item, name in zip(items, names, strict=True):
        try:
            out.append(fn(item))
        except Exception as exc:
            raise TaskError(f"{name} failed: {type(exc).__name__}: {exc}") from exc
    return out, time.perf_counter() - t0


def _run_one(fn, item, name: str, returns: int):
    """Body of one submitted Ray task: its ``returns`` outputs, then the seconds inside ``fn``."""
    t0 = time.perf_counter()
    try:
        out = fn(item)
    except Exception as exc:
        raise TaskError(f"{name} failed: {type(exc).__name__}: {exc}") from exc
    seconds = time.perf_counter() - t0
    return (out, seconds) if returns == 1 else (*_outputs(out, returns), seconds)


def _warm_up() -> int:
    """Import what the jobs import, so the first real batch does not pay for it."""
    import cv2  # noqa: F401
    import torch  # noqa: F401

    import glob3r_ns.frontends.classical
    import glob3r_ns.mvs  # noqa: F401

    return os.getpid()


def _import_ray():
    try:
        import ray
    except ImportError as exc:
        raise ExecutorUnavailable(RAY_MISSING) from exc
    return ray


@dataclass(frozen=True)
class _RayValue:
    ref: Any

    @property
    def key(self) -> str:
        return self.ref.hex()

    def get(self) -> Any:
        import ray

        return ray.get(self.ref)


def _ray_get(ref, name: str, retries: int):
    """``ray.get(ref)``; a failure becomes a ``TaskError`` naming the job (``name``)."""
    import ray

    try:
        return ray.get(ref)
    except ray.exceptions.RayTaskError as err:
        cause = err.cause if isinstance(err.cause, Exception) else None
        if isinstance(cause, TaskError):
            raise TaskError(str(cause)) from err
        raise TaskError(f"{name} failed: {err}") from err
    except ray.exceptions.RayError as err:  # the worker died more often than max_retries
        raise TaskError(f"{name} failed after {retries} retries: {err}") from err


@dataclass
class _RayResult:
    """An output of a submitted task; ``get`` names the job when it failed. In the driver, the
    first read also counts the task's seconds in the executor's stats."""

    ref: Any
    name: str
    retries: int
    timing: Any = None
    stats: ExecutorStats | None = None

    @property
    def key(self) -> str:
        return self.ref.hex()

    def __getstate__(self) -> dict:  # a handle read inside another job carries no driver state
        return {"ref": self.ref, "name": self.name, "retries": self.retries, "timing": None, "stats": None}

    def get(self) -> Any:
        value = _ray_get(self.ref, self.name, self.retries)
        if self.timing is not None and self.stats is not None:
            self.stats.task_seconds += _ray_get(self.timing, self.name, self.retries)
            self.timing = None
        return value


class RayExecutor:
    """Items as Ray tasks (module docstring).

    address: an existing cluster ("auto", "ray://host:10001", "host:6379"), or None to start a
    local Ray runtime for this executor (stopped by ``close``). A runtime that is already
    initialised in this process (``ray.init`` by the caller) is used as it is and left running.
    num_cpus: CPUs of a runtime started here (None: all of this machine's).
    tasks_per_worker: a ``map`` is cut into about this many tasks per worker (CPU slot), and
    never into tasks of fewer than ``min_batch`` items.
    max_retries: resubmissions of a task whose worker died (Ray's own retries).
    """

    kind = "ray"

    def __init__(
        self,
        address: str | None = None,
        num_cpus: int | None = None,
        tasks_per_worker: int = 2,
        min_batch: int = 1,
        max_retries: int = 3,
    ) -> None:
        ray = _import_ray()
        self._ray = ray
        self.stats = ExecutorStats()
        self._started = False
        if not ray.is_initialized():
            kwargs: dict[str, Any] = {
                "include_dashboard": False,
                "logging_level": logging.WARNING,
                "log_to_driver": False,  # worker logs stay in Ray's log folder, off the progress bars
            }
            if address is None:
                kwargs["num_cpus"] = num_cpus
            ray.init(address=address, **kwargs)
            self._started = True
        self.tasks_per_worker = tasks_per_worker
        self.min_batch = min_batch
        self.max_retries = max_retries
        self._remote = ray.remote(_run_batch)
        self._remote_one = ray.remote(_run_one)
        resources = ray.cluster_resources()
        self.num_workers = max(int(resources.get("CPU", 1)), 1)
        self.num_gpus = int(resources.get("GPU", 0))
        # start every worker once, before the first stage needs them (imports take seconds)
        warm = ray.remote(_warm_up)
        self.worker_pids = sorted(set(ray.get([warm.remote() for _ in range(self.num_workers)])))

    def share(self, value: Any) -> Shared:
        return _RayValue(self._ray.put(value))

    def _batch_size(self, n: int, gpu: bool) -> int:
        slots = max(self.num_gpus if gpu and self.num_gpus else self.num_workers, 1)
        return max(self.min_batch, math.ceil(n / (slots * self.tasks_per_worker)))

    def map(
        self, fn, items, *, describe=None, on_done=None, gpu=False, batch=None, threaded=False
    ) -> list[Any]:
        ray = self._ray
        items = list(items)
        if not items:
            return []
        t0 = time.perf_counter()
        size = batch or self._batch_size(len(items), gpu)
        fn_ref = ray.put(fn)
        options: dict[str, Any] = {"max_retries": self.max_retries, "num_cpus": 1}
        if gpu and self.num_gpus > 0:
            options["num_gpus"] = 1
        remote = self._remote.options(**options)
        pending: dict[Any, range] = {}
        for start in range(0, len(items), size):
            span = range(start, min(start + size, len(items)))
            names = [_describe(describe, items[k]) for k in span]
            pending[remote.remote(fn_ref, [items[k] for k in span], names)] = span
        results: list[Any] = [None] * len(items)
        waiting = list(pending)
        try:
            while waiting:
                done, waiting = ray.wait(waiting, num_returns=1)
                for ref in done:
                    span = pending[ref]
                    out, seconds = self._get(ref, [items[k] for k in span], describe)
                    for k, value in zip(span, out, strict=True):
                        results[k] = value
                    self.stats.tasks += 1
                    self.stats.items += len(span)
                    self.stats.task_seconds += seconds
                    if on_done is not None:
                        on_done(len(span))
        except BaseException:
            for ref in waiting:  # a failed or interrupted map leaves no work behind
                ray.cancel(ref)
            raise
        self.stats.map_seconds += time.perf_counter() - t0
        return results

    def submit(self, fn, item, *, describe=None, gpu=False, returns=1) -> list[Shared]:
        options: dict[str, Any] = {"max_retries": self.max_retries, "num_cpus": 1, "num_returns": returns + 1}
        if gpu and self.num_gpus > 0:
            options["num_gpus"] = 1
        name = _describe(describe, item)
        refs = self._remote_one.options(**options).remote(fn, item, name, returns)
        self.stats.tasks += 1
        self.stats.items += 1
        return [
            _RayResult(
                ref, name, self.max_retries, refs[-1] if k == 0 else None, self.stats if k == 0 else None
            )
            for k, ref in enumerate(refs[:-1])
        ]

    def _get(self, ref, items: list, describe) -> tuple[list, float]:
        return _ray_get(ref, _names(items, describe), self.max_retries)

    def close(self) -> None:
        if self._started and self._ray.is_initialized():
            self._ray.shutdown()
        self._started = False


def _names(items: list, describe) -> str:
    names = [_describe(describe, it) for it in items]
    return names[0] if len(names) == 1 else f"a task of {len(names)} jobs ({'; '.join(names)})"


def _usable_cpus() -> int:
    """CPUs this process may run on (its affinity mask where the platform has one)."""
    try:
        return max(len(os.sched_getaffinity(0)), 1)
    except AttributeError:  # macOS, Windows
        return max(os.cpu_count() or 1, 1)


def make_executor(
    kind: Literal["local", "ray"] = "local", address: str | None = None, num_cpus: int | None = None
) -> Executor:
    """The executor ``kind`` names (``ray``: connect to ``address``, or start a local runtime of
    ``num_cpus`` CPUs when it is None)."""
    if kind == "local":
        return LocalExecutor(threads=_usable_cpus())
    if kind == "ray":
        return RayExecutor(address=address, num_cpus=num_cpus)
    raise ValueError(f"unknown executor {kind!r}: use 'local' or 'ray'")
