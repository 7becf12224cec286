"""Where a dataset's sequences run: a local process pool, this process, or a Dask cluster.

Both runners call ``task(spec)`` once per sequence and ``on_done(spec, result)`` in this process
as each finishes, in completion order; the caller (:func:`data_gen.dataset.generate_dataset`)
makes the result independent of that order.
"""

from __future__ import annotations

import multiprocessing
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool

from tctorch.core.errors import SettingsError


def run_local(specs: Sequence, task: Callable, workers: int, retries: int, on_done: Callable,
              on_frame: Callable[[int], None] | None = None) -> None:
    """Run ``task`` on every spec: in this process (``workers <= 1``) or in a spawned process pool.

    Args:
        specs: the sequences (picklable :class:`data_gen.dataset.SequenceSpec`).
        task: ``task(spec) -> entry``, a module-level function (the pool pickles it).
        workers: pool size; ``<= 1`` runs in this process, in order.
        retries: restarts of a pool broken by a dead worker; the sequences not yet finished
            run again.
        on_done: ``on_done(spec, entry)``, called in this process as each sequence finishes.
        on_frame: in this process only: passed as ``task(spec, frame_callback=on_frame)``
            (progress per frame); the task must take that keyword.
    """
    if workers <= 1:
        for s in specs:
            if on_frame is not None:
                on_done(s, task(s, frame_callback=on_frame))
            else:
                on_done(s, task(s))
        return
    todo = list(specs)
    ctx = multiprocessing.get_context("spawn")  # no fork of a process holding Embree/threads
    for attempt in range(retries + 1):
        finished = set()
        with ProcessPoolExecutor(max_workers=min(workers, len(todo)) or 1, mp_context=ctx) as pool:
            futs = {pool.submit(task, s): s for s in todo}
            try:
                for fut in as_completed(futs):
                    on_done(futs[fut], fut.result())
                    finished.add(futs[fut].file)
                return
            except BrokenProcessPool:
                todo = [s for s in todo if s.file not in finished]
                if attempt == retries:
                    raise RuntimeError(f"a worker process died {retries + 1} times; "
                                       f"{len(todo)} sequence(s) not generated (rerun to resume)") from None


def run_dask(specs: Sequence, task: Callable, scheduler, retries: int, on_done: Callable) -> None:
    """Run ``task`` on every spec on a Dask cluster (``client.map`` with ``retries``).

    ``scheduler`` is an address (``"tcp://host:8786"``, a client is opened and closed here) or a
    ``distributed.Client``. Task keys name the file and its settings hash, so a rerun of other
    settings never collides with a cached result.
    """
    from distributed import Client
    from distributed import as_completed as dask_completed
    if isinstance(scheduler, str):
        try:
            client = Client(scheduler)
        except (ValueError, TypeError) as e:  # distributed's parse of the address
            raise SettingsError(f"scheduler: not a Dask scheduler address ({e}); expected e.g. tcp://host:8786") \
                from None
    else:
        client = scheduler
    try:
        futs = client.map(task, specs, pure=False, retries=retries,
                          key=[f"tcgen-{s.file}-{s.settings_hash[:12]}" for s in specs])
        index = {f.key: s for f, s in zip(futs, specs)}
        for fut in dask_completed(futs):
            on_done(index[fut.key], fut.result())
    finally:
        if isinstance(scheduler, str):
            client.close()


__all__ = ["run_dask", "run_local"]
