"""One way to run independent jobs on local processes: the evaluate stage's domains and the sweep's cells.

Every job is seeded by its own inputs, so results never depend on the worker count or on the order
in which jobs finish; callers collect them by index.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Any


def run_jobs(
    fn: Callable[..., Any],
    jobs: Sequence[tuple],
    workers: int,
    initializer: Callable[[], None] | None = None,
) -> Iterator[tuple[int, Any]]:
    """Yield ``(index, fn(*jobs[index]))`` as each job finishes.

    One worker runs the jobs in order in this process (what a sweep cell, itself a worker, uses);
    more run them on a process pool whose workers first call ``initializer``.
    """
    if workers <= 1:
        for k, job in enumerate(jobs):
            yield k, fn(*job)
        return
    with ProcessPoolExecutor(workers, initializer=initializer) as pool:
        futures = {pool.submit(fn, *job): k for k, job in enumerate(jobs)}
        for future in as_completed(futures):
            yield futures[future], future.result()
