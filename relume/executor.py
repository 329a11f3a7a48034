"""Where the independent tasks of a stage run: one interface; serial, thread, process and Dask
backends.

Every parallel stage of the method is "map one function over work items" (images for hole
filling and synthesis, edges for the map subdivision, validation triples for the trust maps),
with large read-only inputs common to all items (the field, the maps of a level). The stages
pass those inputs explicitly::

    def edge_task(edge, inputs):            # a module-level function of a stage module
        return midpoint(inputs["maps"], *edge)

    with executor_from_config(config.execution) as executor:
        results = list(executor.map(edge_task, edges, {"maps": maps}, chunksize=16))

:meth:`Executor.map` yields the results **in the order of the items**, whatever the backend,
the number of workers or the chunking, so a stage that folds them in that order gives the same
bytes everywhere. A task must treat ``inputs`` as read-only and depend on nothing else that
differs between workers.

Backends
--------
:class:`SerialExecutor`
    ``task(item, inputs)`` in a loop, in this process.
:class:`ThreadExecutor`
    a thread pool sharing ``inputs`` as they are. Useful because the heavy numba kernels are
    compiled with ``nogil=True``. numba's workqueue threading layer must not be entered by two
    threads at once (it aborts the process), so a task that would launch a ``parallel=True``
    kernel asks :func:`may_launch_parallel_kernels` and runs the kernel's serial twin
    instead, which gives the same numbers.
:class:`ProcessExecutor`
    worker processes, started by ``fork``, ``spawn`` or ``forkserver``. The inputs reach each
    worker once per map, never per task. With ``fork`` a new pool is forked for each map after
    the inputs are registered, so they are inherited without a copy. With ``spawn`` and
    ``forkserver`` the pool lives as long as the executor; for each map the inputs are
    pickled once with every numpy array replaced by a reference into one memory-mapped
    temporary file (:class:`_ArrayFile`), and a worker maps that file copy-on-write and
    unpickles the small rest on its first task of the map. This covers objects that hold
    arrays (``UpsampledMaps``: its bit-packed shadow maps and each sparse highlight layer;
    ``Segmentation``) without changing them. A temporary file rather than
    ``multiprocessing.shared_memory`` because ``/dev/shm`` is often 64 MiB in containers and
    a full tmpfs kills the writer with SIGBUS; the page cache shares the file's pages the same
    way. The file is deleted when the map ends, normally or by an exception (also
    KeyboardInterrupt), and at the latest by :meth:`Executor.close`.
:class:`DaskExecutor`
    chunks of items as dask tasks, on dask's local scheduler or a ``dask.distributed``
    cluster (below).

Choosing one: :func:`executor_from_config` reads the configuration's ``execution`` section
(:class:`relume.config.ExecutionConfig`); ``start_method="auto"`` is :func:`auto_start_method`.
Executors are context managers; leaving the ``with`` block releases pools and files.

numba's threading layer is pinned to ``workqueue`` (:func:`use_workqueue_layer`) when
``relume`` is imported and again in every worker process, whatever ``NUMBA_THREADING_LAYER``
says and whether or not numba was imported first: GNU OpenMP aborts in a forked child, and
workqueue costs nothing on a few cores.

The Dask executor
-----------------
:class:`DaskExecutor` (``execution.backend = "dask"``, ``--executor dask``) runs each chunk of
``chunksize`` items as one dask task, where ``execution.scheduler`` (``--scheduler``) says:

* dask's local scheduler (no scheduler, or ``"processes"``): ``dask.multiprocessing.get`` on
  a pool of :class:`ProcessExecutor` workers, so the inputs reach each worker once per map
  as they do there (inherited by fork, or the array file); a task of dask's graph carries
  only the map's token and the file's name, never the inputs, because dask's local
  schedulers pickle a task's dependencies with every task. ``"threads"``:
  ``dask.threaded.get`` sharing the inputs, serial kernel twins as in a
  :class:`ThreadExecutor`. Both need only the ``dask`` package. A map gives dask
  :data:`WAVE_PER_WORKER` chunks per worker at a time (one ``get`` call, whose results are
  held until they are yielded), which bounds the memory of a long map; a task's exception
  is raised when its wave is computed.
* a ``dask.distributed`` cluster (an address such as ``"tcp://host:8786"``, or in the
  Python API a ``Client`` or a cluster object such as ``LocalCluster``; ``pip install
  'relume[cluster]'``): the inputs go to every worker once per map
  (``client.scatter([inputs], broadcast=True)``), the chunks are submitted
  (``client.submit``), at most :data:`IN_FLIGHT_PER_THREAD` per worker thread at a time,
  and each result is yielded in item order and released as soon as it is taken; the
  scattered inputs are cancelled when the map ends. A worker pins numba's threading layer
  on its first task (like a process worker's initializer), and a worker with several
  threads runs the serial kernel twins. :meth:`DaskExecutor.close` closes the client the
  executor made (a ``Client`` passed in stays open: its owner closes it).

Every backend gives the same bytes, so the scheduler, like the rest of ``execution``, is not
part of a result's hash.

The tiled stages (issue 14, :mod:`relume.tiling`) use this interface as it is: the whole
image's context first, then one task per tile that runs the tile's stages in sequence
(segmentation, maps, synthesis; or its fit, for a model) on its crop, reading that crop of
the capture itself (from its zarr store) and writing its core into the output store and a
result record into the work folder; a killed run resumes with the tiles that have no record.
One task per tile, not a tiles x stages graph: a tile's intermediate state (its segmentation
and dense maps, most of the 1.8-2.0 GiB a 512-px tile holds) stays in the worker that made it
instead of travelling between tasks, and tiles do not depend on each other, so such a graph
would have no edges between them to schedule by; the price is that a tile killed midway
starts again from its segmentation.
"""

from __future__ import annotations

import contextlib
import functools
import itertools
import io
import mmap
import os
import pickle
import sys
import tempfile
import threading
from abc import ABC, abstractmethod
from pathlib import Path
from typing import Callable, Iterable, Iterator

import numpy as np

BACKENDS = ("serial", "thread", "process", "dask")
START_METHODS = ("auto", "spawn", "fork", "forkserver")

Task = Callable[[object, dict], object]


# ---------------------------------------------------------------------------------------------
# numba's threading layer
# ---------------------------------------------------------------------------------------------

def use_workqueue_layer() -> None:
    """Make numba's parallel kernels use its own ``workqueue`` threading layer.

    Overrides ``NUMBA_THREADING_LAYER`` (numba reads it at import and re-reads it when it
    changes) and, if numba is already imported, its config; effective as long as no parallel
    kernel has run yet in this process."""
    os.environ["NUMBA_THREADING_LAYER"] = "workqueue"
    config = sys.modules.get("numba.core.config")
    if config is not None:
        config.THREADING_LAYER = "workqueue"


def launched_threading_layer() -> str | None:
    """The threading layer numba has started in this process, or None before any parallel
    kernel ran."""
    parallel = sys.modules.get("numba.np.ufunc.parallel")
    return None if parallel is None else parallel._threading_layer


_WORKER_THREAD = threading.local()


def may_launch_parallel_kernels() -> bool:
    """False in a worker thread of a :class:`ThreadExecutor`: there a ``parallel=True`` numba
    kernel must run its serial twin (the workqueue layer aborts on concurrent launches)."""
    return not getattr(_WORKER_THREAD, "active", False)


# ---------------------------------------------------------------------------------------------
# The interface
# ---------------------------------------------------------------------------------------------

class Executor(ABC):
    """Maps a task over work items with explicit inputs; results in item order (module doc).

    Attributes
    ----------
    workers : tasks that may run at once.
    """

    workers: int = 1

    def map(self, task: Task, items: Iterable, inputs: dict | None = None,
            chunksize: int = 8) -> Iterator:
        """``task(item, inputs)`` for every item, yielded in the order of ``items``.

        ``task`` must be a module-level function (process workers import it by name);
        ``inputs`` are read-only for the tasks; ``chunksize`` items travel to a process
        worker together. An exception of a task is raised here, at its item, and the tasks
        not started yet are cancelled. One worker, or fewer than two items, run here in
        this process (a pool would only cost its start)."""
        items = list(items)
        inputs = {} if inputs is None else inputs
        if self.workers <= 1 or len(items) < 2:
            return (task(item, inputs) for item in items)
        return self._map_in_pool(task, items, inputs, chunksize)

    @abstractmethod
    def _map_in_pool(self, task: Task, items: list, inputs: dict, chunksize: int) -> Iterator:
        """:meth:`map` over two or more items with two or more workers."""

    def close(self) -> None:
        """Release pools and temporary files (the executor can be used again afterwards)."""

    def __enter__(self) -> "Executor":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"{type(self).__name__}(workers={self.workers})"


class SerialExecutor(Executor):
    """Every task in this process, one after the other."""

    def _map_in_pool(self, task, items, inputs, chunksize):
        return (task(item, inputs) for item in items)


def _in_worker_thread(task: Task, inputs: dict, item):
    _WORKER_THREAD.active = True
    return task(item, inputs)


class ThreadExecutor(Executor):
    """A pool of ``workers`` threads sharing the inputs (for tasks whose time is spent in
    numba kernels compiled with ``nogil=True``, OpenCV and numpy)."""

    def __init__(self, workers: int = 2):
        self.workers = max(int(workers), 1)
        self._pool = None

    def _map_in_pool(self, task, items, inputs, chunksize):
        if self._pool is None:
            from concurrent.futures import ThreadPoolExecutor

            use_workqueue_layer()
            self._pool = ThreadPoolExecutor(self.workers, thread_name_prefix="relume")
        yield from self._pool.map(functools.partial(_in_worker_thread, task, inputs), items)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None


# ---------------------------------------------------------------------------------------------
# Processes
# ---------------------------------------------------------------------------------------------

#: Inputs of the running maps, by token: filled in the parent before a fork (the children
#: inherit it), or in a spawned worker from the map's array file on its first task.
_INPUTS: dict[str, dict] = {}
_TOKENS = itertools.count()


def _start_worker() -> None:  # pragma: no cover - runs in worker processes
    use_workqueue_layer()


def _run_in_worker(token: str, source, task: Task, item):  # pragma: no cover - in workers
    inputs = _INPUTS.get(token)
    if inputs is None:
        _INPUTS.clear()                      # the previous map's inputs: no longer needed
        inputs = _INPUTS[token] = _ArrayFile.read(*source)
    return task(item, inputs)


class _ArrayFile:
    """Inputs as one temporary file: the pickle of everything but the numpy arrays, then the
    arrays' bytes (64-byte aligned), which the pickle references by offset."""

    ALIGN = 64
    SMALLEST = 1024  # arrays of fewer bytes stay inside the pickle

    def __init__(self, inputs: dict, folder: str | None = None):
        arrays: list[np.ndarray] = []
        buffer = io.BytesIO()
        pickler = pickle.Pickler(buffer, protocol=pickle.HIGHEST_PROTOCOL)
        size = 0

        def reference(obj):
            nonlocal size
            if not isinstance(obj, np.ndarray) or obj.dtype.hasobject or obj.nbytes < self.SMALLEST:
                return None
            transposed = obj.flags.f_contiguous and not obj.flags.c_contiguous
            data = np.ascontiguousarray(obj.T if transposed else obj)
            offset = size
            arrays.append(data)
            size = _aligned(size + data.nbytes, self.ALIGN)
            return offset, data.dtype, data.shape, transposed

        pickler.persistent_id = reference
        pickler.dump(inputs)
        payload = buffer.getvalue()
        self.start = _aligned(len(payload), self.ALIGN)
        handle, self.path = tempfile.mkstemp(prefix="relume-", suffix=".inputs", dir=folder)
        try:
            with os.fdopen(handle, "wb") as out:
                out.write(payload)
                offset = 0
                for data in arrays:
                    out.seek(self.start + offset)
                    out.write(data.reshape(-1).view(np.uint8).data)
                    offset = _aligned(offset + data.nbytes, self.ALIGN)
                out.truncate(max(self.start + size, len(payload)))
        except BaseException:
            self.delete()
            raise
        self.source = (self.path, len(payload), self.start)

    @staticmethod
    def read(path: str, length: int, start: int) -> dict:
        """The inputs, their arrays views of a private copy-on-write mapping of the file."""
        with open(path, "rb") as handle:
            mapped = mmap.mmap(handle.fileno(), 0, access=mmap.ACCESS_COPY)

        class Unpickler(pickle.Unpickler):
            def persistent_load(self, ref):
                offset, dtype, shape, transposed = ref
                count = int(np.prod(shape, dtype=np.int64))
                array = np.frombuffer(mapped, dtype, count, start + offset).reshape(shape)
                return array.T if transposed else array

        return Unpickler(io.BytesIO(mapped[:length])).load()

    def delete(self) -> bool:
        """Remove the file; False where the system refuses while workers map it (Windows)."""
        try:
            os.unlink(self.path)
        except FileNotFoundError:
            pass
        except PermissionError:
            return False
        return True


def _aligned(offset: int, align: int) -> int:
    return (offset + align - 1) // align * align


class ProcessExecutor(Executor):
    """``workers`` processes started by ``start_method`` (module docstring for how the
    inputs travel).

    Parameters
    ----------
    workers : processes.
    start_method : ``"fork"``, ``"spawn"`` or ``"forkserver"`` (``"auto"``:
        :func:`auto_start_method`).
    temporary_folder : where the array files of spawned workers go (default the system's).
    """

    def __init__(self, workers: int = 2, start_method: str = "auto",
                 temporary_folder: str | Path | None = None):
        import multiprocessing

        self.workers = max(int(workers), 1)
        self.start_method = auto_start_method() if start_method == "auto" else start_method
        self._context = multiprocessing.get_context(self.start_method)
        self._folder = None if temporary_folder is None else str(temporary_folder)
        self._pool = None
        self._undeleted: list[_ArrayFile] = []

    def __repr__(self) -> str:
        return f"ProcessExecutor(workers={self.workers}, start_method={self.start_method!r})"

    def _map_in_pool(self, task, items, inputs, chunksize):
        with self._workers_holding(inputs, len(items)) as (pool, run):
            yield from pool.map(functools.partial(run, task), items, chunksize=chunksize)

    @contextlib.contextmanager
    def _workers_holding(self, inputs: dict, tasks: int):
        """A pool whose workers reach ``inputs`` once each (module docstring), and the
        function ``run(task, item)`` to send it; both valid inside the ``with`` only."""
        use_workqueue_layer()
        token = f"{os.getpid()}-{next(_TOKENS)}"
        if self.start_method == "fork":
            with self._forked_pool(token, inputs, tasks) as pool:
                yield pool, functools.partial(_run_in_worker, token, None)
        else:
            with self._spawned_pool(inputs) as (pool, source):
                yield pool, functools.partial(_run_in_worker, token, source)

    @contextlib.contextmanager
    def _forked_pool(self, token: str, inputs: dict, tasks: int):
        from concurrent.futures import ProcessPoolExecutor

        _INPUTS[token] = inputs
        try:
            pool = ProcessPoolExecutor(min(self.workers, tasks), mp_context=self._context,
                                       initializer=_start_worker)
            try:
                yield pool
            finally:
                pool.shutdown(wait=True, cancel_futures=True)
        finally:
            del _INPUTS[token]

    @contextlib.contextmanager
    def _spawned_pool(self, inputs: dict):
        from concurrent.futures.process import BrokenProcessPool

        arrays = _ArrayFile(inputs, self._folder)
        try:
            yield self._started_pool(), arrays.source
        except (BrokenProcessPool, KeyboardInterrupt):
            self._stop_pool()
            raise
        finally:
            if not arrays.delete():
                self._undeleted.append(arrays)

    def _started_pool(self):
        if self._pool is None:
            from concurrent.futures import ProcessPoolExecutor

            self._pool = ProcessPoolExecutor(self.workers, mp_context=self._context,
                                             initializer=_start_worker)
        return self._pool

    def _stop_pool(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def close(self) -> None:
        self._stop_pool()
        self._undeleted = [f for f in self._undeleted if not f.delete()]


# ---------------------------------------------------------------------------------------------
# Dask
# ---------------------------------------------------------------------------------------------

#: dask's local schedulers, by the names dask gives them; any other ``scheduler`` is a cluster.
LOCAL_SCHEDULERS = ("processes", "threads")
#: Chunks a local map gives dask at once, per worker: one ``get`` call computes them together
#: and their results wait until they are yielded, so this bounds the memory of a map.
WAVE_PER_WORKER = 4
#: Chunks a map keeps submitted to a cluster, per worker thread.
IN_FLIGHT_PER_THREAD = 4


def _chunked(items: list, chunksize: int) -> list[list]:
    size = max(int(chunksize), 1)
    return [items[start:start + size] for start in range(0, len(items), size)]


def _run_chunk_in_thread(task: Task, inputs: dict, chunk: list) -> list:
    _WORKER_THREAD.active = True
    return [task(item, inputs) for item in chunk]


def _run_chunk_in_process(run, task: Task, chunk: list) -> list:  # pragma: no cover - workers
    return [run(task, item) for item in chunk]


def _run_chunk_on_cluster(task: Task, chunk: list, inputs: dict) -> list:  # pragma: no cover
    from distributed import get_worker

    use_workqueue_layer()  # before the worker's first parallel kernel
    # A worker with several threads runs several tasks at once: serial kernel twins there.
    _WORKER_THREAD.active = get_worker().state.nthreads > 1
    return [task(item, inputs) for item in chunk]


def _import_distributed(scheduler):
    """The ``distributed`` package, or a ConfigError that says how to install it."""
    from relume.errors import ConfigError

    try:
        import distributed
    except ImportError as error:
        raise ConfigError(
            f"execution.scheduler (--scheduler) is {scheduler!r}: running on a dask cluster "
            f"needs the 'distributed' package, which is not installed\n"
            f"  fix: pip install 'relume[cluster]', or leave the scheduler unset for dask's "
            f"local scheduler") from error
    return distributed


class DaskExecutor(Executor):
    """Chunks of ``chunksize`` items as dask tasks, on dask's local scheduler or on a
    ``dask.distributed`` cluster (module docstring).

    Parameters
    ----------
    workers : local workers (on a cluster its worker threads count instead).
    scheduler : None or ``"processes"``: dask's local multiprocessing scheduler, its worker
        processes started by ``start_method`` and reaching the inputs as a
        :class:`ProcessExecutor`'s do; ``"threads"``: dask's threaded scheduler sharing the
        inputs (serial kernel twins, as a :class:`ThreadExecutor`); an address
        (``"tcp://host:8786"``), a ``distributed.Client`` (its owner closes it) or a cluster
        object (``LocalCluster``, ...): that cluster, the inputs scattered to every worker
        once per map.
    start_method, temporary_folder : as for :class:`ProcessExecutor` (local processes only).
    """

    def __init__(self, workers: int = 2, scheduler=None, start_method: str = "auto",
                 temporary_folder: str | Path | None = None):
        import dask  # noqa: F401 - the local schedulers need only dask

        self.scheduler = "processes" if scheduler is None else scheduler
        self._local_workers = max(int(workers), 1)
        self._processes = None
        self._client = None
        if self.scheduler == "processes":
            self._processes = ProcessExecutor(workers, start_method, temporary_folder)
        elif not self.local:
            self._connected()   # a wrong address fails here, before any work

    @property
    def local(self) -> bool:
        """Whether the tasks run on dask's local scheduler (else on a cluster)."""
        return isinstance(self.scheduler, str) and self.scheduler in LOCAL_SCHEDULERS

    @property
    def workers(self) -> int:
        if self.local:
            return self._local_workers
        return max(sum(self._connected().nthreads().values()), 1)

    def __repr__(self) -> str:
        scheduler = self.scheduler if isinstance(self.scheduler, str) else \
            type(self.scheduler).__name__
        workers = f", workers={self._local_workers}" if self.local else ""
        return f"DaskExecutor(scheduler={scheduler!r}{workers})"

    def map(self, task: Task, items: Iterable, inputs: dict | None = None,
            chunksize: int = 8) -> Iterator:
        """:meth:`Executor.map`; on a cluster even one item runs there. An exception of a task
        on the local scheduler is raised when the wave of chunks holding it is computed, after
        the items before that wave (:data:`WAVE_PER_WORKER`)."""
        if self.local:
            return super().map(task, items, inputs, chunksize)
        items = list(items)
        if not items:
            return iter(())
        return self._map_on_cluster(task, items, {} if inputs is None else inputs, chunksize)

    def _map_in_pool(self, task, items, inputs, chunksize):
        chunks = _chunked(items, chunksize)
        if self.scheduler == "threads":
            import dask.threaded

            yield from self._in_waves(dask.threaded.get,
                                      functools.partial(_run_chunk_in_thread, task, inputs),
                                      chunks, num_workers=self.workers, chunksize=1)
            return
        import dask.multiprocessing

        with self._processes._workers_holding(inputs, len(chunks)) as (pool, run):
            yield from self._in_waves(dask.multiprocessing.get,
                                      functools.partial(_run_chunk_in_process, run, task),
                                      chunks, pool=pool, optimize_graph=False,
                                      chunksize=1)   # our chunks are dask's tasks: one each

    def _in_waves(self, get, run_chunk, chunks: list, **options) -> Iterator:
        """``run_chunk(chunk)`` for every chunk as one dask task, a wave of chunks per
        ``get`` call; the results flattened in order."""
        name = f"relume-map-{os.getpid()}-{next(_TOKENS)}"
        wave = WAVE_PER_WORKER * self.workers
        for start in range(0, len(chunks), wave):
            keys = [(name, index) for index in range(start, min(start + wave, len(chunks)))]
            graph = {key: (functools.partial(run_chunk, chunks[key[1]]),) for key in keys}
            for results in get(graph, keys, **options):
                yield from results

    def _map_on_cluster(self, task, items, inputs, chunksize):
        from collections import deque

        client = self._connected()
        chunks = iter(_chunked(items, chunksize))
        [shared] = client.scatter([inputs], broadcast=True, hash=False)
        pending = deque()

        def submit_next() -> None:
            chunk = next(chunks, None)
            if chunk is not None:
                pending.append(client.submit(_run_chunk_on_cluster, task, chunk, shared,
                                             pure=False))

        try:
            for _ in range(IN_FLIGHT_PER_THREAD * self.workers):
                submit_next()
            while pending:
                results = pending.popleft().result()   # the future is released here
                submit_next()
                yield from results
        finally:
            client.cancel([*pending, shared])

    def _connected(self):
        """The ``distributed.Client`` of the cluster (connected again after :meth:`close`)."""
        if self._client is None:
            from relume.errors import ConfigError

            distributed = _import_distributed(self.scheduler)
            if isinstance(self.scheduler, distributed.Client):
                return self.scheduler
            try:
                self._client = distributed.Client(self.scheduler, set_as_default=False)
            except OSError as error:
                raise ConfigError(
                    f"execution.scheduler (--scheduler) is {self.scheduler!r}, and no dask "
                    f"scheduler answers there: {error}\n  fix: start one ('dask scheduler', "
                    f"then 'dask worker ADDRESS' on each machine) or correct the address"
                ) from error
        return self._client

    def close(self) -> None:
        if self._processes is not None:
            self._processes.close()
        if self._client is not None:
            self._client.close()
            self._client = None


# ---------------------------------------------------------------------------------------------
# From the configuration
# ---------------------------------------------------------------------------------------------

def auto_start_method() -> str:
    """``fork`` on Linux, ``spawn`` elsewhere.

    Forking is the fastest start (no interpreter start-up, no imports, inputs shared
    copy-on-write) and safe on Linux because numba runs on its fork-safe workqueue layer
    (:func:`use_workqueue_layer`); if numba already started another layer (a parallel kernel
    ran before ``relume`` was imported, GNU OpenMP aborts in forked children), ``spawn``.
    macOS has fork, but system libraries (Accelerate, Objective-C runtime) are unsafe in a
    forked child, which is why Python's own default there is spawn; Windows has no fork."""
    if sys.platform.startswith("linux") and launched_threading_layer() in (None, "workqueue", "tbb"):
        return "fork"
    return "spawn"


def available_cores() -> int:
    """Cores this process may run on (the affinity mask where the system has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - macOS, Windows
        return os.cpu_count() or 1


def executor_from_config(execution=None, workers: int | None = None) -> Executor:
    """The executor an :class:`relume.config.ExecutionConfig` asks for (defaults when None);
    ``workers`` (the CLI's ``--workers``) overrides ``execution.workers``; 0 means
    :func:`available_cores`."""
    import multiprocessing

    from relume.config import ExecutionConfig
    from relume.errors import ConfigError

    execution = execution or ExecutionConfig()
    if execution.backend not in BACKENDS:
        raise ConfigError(f"execution.backend is {execution.backend!r}; allowed: "
                          f"{', '.join(BACKENDS)}")
    if execution.start_method not in START_METHODS:
        raise ConfigError(f"execution.start_method is {execution.start_method!r}; allowed: "
                          f"{', '.join(START_METHODS)}")
    if execution.start_method not in ("auto", *multiprocessing.get_all_start_methods()):
        raise ConfigError(f"execution.start_method is {execution.start_method!r}, which "
                          f"{sys.platform} does not have; allowed here: auto, "
                          f"{', '.join(multiprocessing.get_all_start_methods())}")
    scheduler = execution.scheduler
    if scheduler is not None and execution.backend != "dask":
        raise ConfigError(f"execution.scheduler is {scheduler!r}, which only the dask backend "
                          f"uses, and execution.backend is {execution.backend!r}; allowed: "
                          f"backend 'dask' (--executor dask), or no scheduler")
    if execution.backend == "dask" and scheduler not in (None, *LOCAL_SCHEDULERS):
        return DaskExecutor(scheduler=scheduler)   # a cluster: its workers count
    count = execution.workers if workers is None else workers
    if int(count) < 0:
        raise ConfigError(f"execution.workers is {count}; allowed: 0 (all cores) or more")
    count = int(count) or available_cores()
    if execution.backend == "serial" or count == 1:
        return SerialExecutor()
    if execution.backend == "thread":
        return ThreadExecutor(count)
    if execution.backend == "dask":
        return DaskExecutor(count, scheduler, execution.start_method)
    return ProcessExecutor(count, execution.start_method)


@contextlib.contextmanager
def open_executor(executor: Executor | None = None, execution=None,
                  workers: int | None = None) -> Iterator[Executor]:
    """``executor`` itself when given (its owner closes it), else one from ``execution`` and
    ``workers`` (:func:`executor_from_config`), closed on leaving."""
    if executor is not None:
        yield executor
        return
    with executor_from_config(execution, workers) as made:
        yield made


def counted(results: Iterable, bar) -> Iterator:
    """Yield ``results``, advancing the progress ``bar`` by one for each."""
    for result in results:
        yield result
        bar.update()
