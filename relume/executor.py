"""Where the independent tasks of a stage run: one interface, serial, thread and process backends.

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

Choosing one: :func:`executor_from_config` reads the configuration's ``execution`` section
(:class:`relume.config.ExecutionConfig`); ``start_method="auto"`` is :func:`auto_start_method`.
Executors are context managers; leaving the ``with`` block releases pools and files.

numba's threading layer is pinned to ``workqueue`` (:func:`use_workqueue_layer`) when
``relume`` is imported and again in every worker process, whatever ``NUMBA_THREADING_LAYER``
says and whether or not numba was imported first: GNU OpenMP aborts in a forked child, and
workqueue costs nothing on a few cores.

A Dask executor (later: tiles x stages)
---------------------------------------
The interface is what a ``dask.distributed`` backend would implement:

* ``map(task, items, inputs, chunksize)``: ``client.scatter(inputs, broadcast=True)`` once per
  map (or ``hash=True`` so that inputs that stay the same across stages, the field and its
  segmentation, are scattered once per run), then ``client.map(task, items,
  inputs=scattered)``, batched by ``chunksize``, and ``yield`` each future's result in item
  order (``client.gather`` on the futures in order), releasing the futures as it goes so
  memory stays bounded like the streamed synthesis.
* Items become ``(tile, index)`` pairs when the stages are tiled: a task then receives its
  tile's slice of the scattered inputs, and stages chain as futures (``maps`` of level 1 feed
  level 2) instead of materialising between maps. The per-item ordering contract and the
  read-only inputs are what make that a change of backend only.
* ``close()``: release the scattered data (and the client if the executor made it).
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

BACKENDS = ("serial", "thread", "process")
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
        use_workqueue_layer()
        token = f"{os.getpid()}-{next(_TOKENS)}"
        if self.start_method == "fork":
            yield from self._map_forked(token, task, items, inputs, chunksize)
        else:
            yield from self._map_spawned(token, task, items, inputs, chunksize)

    def _map_forked(self, token, task, items, inputs, chunksize):
        from concurrent.futures import ProcessPoolExecutor

        _INPUTS[token] = inputs
        try:
            pool = ProcessPoolExecutor(min(self.workers, len(items)), mp_context=self._context,
                                       initializer=_start_worker)
            try:
                yield from pool.map(functools.partial(_run_in_worker, token, None, task), items,
                                    chunksize=chunksize)
            finally:
                pool.shutdown(wait=True, cancel_futures=True)
        finally:
            del _INPUTS[token]

    def _map_spawned(self, token, task, items, inputs, chunksize):
        from concurrent.futures.process import BrokenProcessPool

        arrays = _ArrayFile(inputs, self._folder)
        try:
            pool = self._started_pool()
            yield from pool.map(functools.partial(_run_in_worker, token, arrays.source, task),
                                items, chunksize=chunksize)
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
    count = execution.workers if workers is None else workers
    if int(count) < 0:
        raise ConfigError(f"execution.workers is {count}; allowed: 0 (all cores) or more")
    count = int(count) or available_cores()
    if execution.backend == "serial" or count == 1:
        return SerialExecutor()
    if execution.backend == "thread":
        return ThreadExecutor(count)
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
