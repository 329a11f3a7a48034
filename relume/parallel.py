"""Running independent tasks in forked worker processes.

The stages share their large inputs (the field, the maps of a level) with the workers through
``fork``: a task reads them from a module-level dictionary filled before the pool starts, so
nothing large is pickled. Results come back in the order of the items, so a result never
depends on the number of workers. The standard library's ``ProcessPoolExecutor`` does the
work; this module only fixes the choices every stage makes the same way.
"""

from __future__ import annotations

from typing import Callable, Iterable, Iterator


def fork_map(task: Callable, items: list, workers: int, chunksize: int = 8) -> Iterator:
    """``map(task, items)`` in ``workers`` forked processes, in order; here for one worker
    (or fewer than two items)."""
    if workers <= 1 or len(items) < 2:
        yield from map(task, items)
        return
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("fork")) as pool:
        yield from pool.map(task, items, chunksize=chunksize)


def counted(results: Iterable, bar) -> Iterator:
    """Yield ``results``, advancing the progress ``bar`` by one for each."""
    for result in results:
        yield result
        bar.update()
