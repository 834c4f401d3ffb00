"""Run a campaign's trials in parallel, store each as it finishes, resume after an interruption.

Reproducibility does not depend on how the work is spread:

* trial i always draws from its own stream, SeedSequence(root, spawn_key=(i,))
  (verification/campaign.py, :class:`TrialSpec`);
* trials are grouped into chunks by index, chunk c = {i : i // batch = c}, never
  by worker count; on resume a chunk runs with only its missing trials;
* the trial function must give every trial the same result whatever other
  trials share its batch (the tests check this for the toy function).

Backends: in this process (``workers=1``), a local process pool
(``ProcessPoolExecutor``, spawn context, the default with ``workers`` = CPU
count) or a Dask distributed cluster (``scheduler="tcp://host:8786"`` or a
``distributed.Client``).  Only this process writes the SQLite store
(verification/store.py), one transaction per finished chunk, so an interrupted
campaign loses at most the chunks in flight.

The trial function contract: ``trial_fn(campaign, specs) -> list[TrialResult]``,
one result per spec, in the order of ``specs``, with every metric of
verification/requirements.py :data:`METRICS`.  It must be importable by the
workers: give it as ``"package.module:function"`` or as a module-level function.
"""
from __future__ import annotations

import enum
import importlib
import multiprocessing
import os
import sys
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from typing import Callable, NamedTuple

from plants.checks import InputError
from .campaign import Campaign, TrialResult, TrialSpec
from .requirements import check_metrics, margins, trial_passed
from .store import StoredTrial, TrialStore

__all__ = ["Backend", "RunReport", "TrialFunctionError", "resolve_trial_fn", "trial_fn_name", "plan_chunks",
           "run_chunk", "run_campaign", "to_stored"]


class Backend(enum.Enum):
    INLINE = "inline"
    PROCESS = "process"
    DASK = "dask"


class TrialFunctionError(RuntimeError):
    """The trial function broke its contract or raised (a bug, not bad input)."""


class RunReport(NamedTuple):
    trials: int             #: trials in the campaign
    stored_before: int      #: already in the store when the run started (resumed)
    simulated: int          #: simulated by this run
    elapsed_s: float        #: s, wall time of this run
    backend: Backend
    workers: int


def resolve_trial_fn(ref) -> Callable:
    """A callable from ``"package.module:function"`` (or a callable, passed through)."""
    if callable(ref):
        return ref
    if not isinstance(ref, str) or ref.count(":") != 1:
        raise InputError(f"trial function {ref!r}: must be 'package.module:function'")
    mod_name, fn_name = ref.split(":")
    try:
        mod = importlib.import_module(mod_name)
    except ModuleNotFoundError as exc:
        raise InputError(f"trial function {ref!r}: cannot import {mod_name} ({exc})") from None
    fn = getattr(mod, fn_name, None)
    if not callable(fn):
        raise InputError(f"trial function {ref!r}: {mod_name} has no function {fn_name}")
    return fn


def trial_fn_name(fn) -> str:
    """``"module:function"`` of a module-level function (or the string itself)."""
    if isinstance(fn, str):
        return fn
    return f"{fn.__module__}:{fn.__qualname__}"


def _portable(fn):
    # Send a reference the workers can import; a lambda or local function cannot be sent to another process.
    if isinstance(fn, str):
        return fn
    name = trial_fn_name(fn)
    if "<" in fn.__qualname__ or fn.__module__ == "__main__":
        raise InputError(f"trial function {name}: must be a module-level function of an importable module "
                         "to run in worker processes")
    return name


def plan_chunks(trials: int, batch: int, done=()) -> list[list[int]]:
    """Missing indices grouped by chunk (i // batch), in index order."""
    done = set(done)
    chunks: dict[int, list[int]] = {}
    for i in range(trials):
        if i not in done:
            chunks.setdefault(i // batch, []).append(i)
    return [chunks[c] for c in sorted(chunks)]


def prepare_context(trial_fn, campaign: Campaign):
    """The trial function's context for ``campaign``: ``trial_fn.prepare(campaign)`` if it has one, else None.

    A trial function may carry a ``prepare`` attribute: work that every chunk needs and that does not
    depend on the trials (the controller design of verification/trial.py).  The runner calls it once
    where the campaign starts and passes the result to every chunk as ``context=``, instead of each
    worker process doing it again; the result must be picklable and must not depend on where it runs.
    """
    prepare = getattr(resolve_trial_fn(trial_fn), "prepare", None)
    return None if prepare is None else prepare(campaign)


def _import_trial_fn(trial_fn) -> None:
    """Pool warm-up: import the trial function's modules while the parent prepares the context."""
    resolve_trial_fn(trial_fn)


def run_chunk(trial_fn, campaign: Campaign, indices: list[int], context=None) -> list[TrialResult]:
    """Simulate one chunk (runs in a worker).  Checks the trial function's side of the contract."""
    fn = resolve_trial_fn(trial_fn)
    specs = [TrialSpec(index=int(i), root_seed=campaign.seed) for i in indices]
    results = list(fn(campaign, specs) if context is None else fn(campaign, specs, context=context))
    if len(results) != len(specs):
        raise TrialFunctionError(f"{trial_fn_name(trial_fn)}: returned {len(results)} results for {len(specs)} trials")
    for spec, res in zip(specs, results):
        if not isinstance(res, TrialResult) or int(res.index) != spec.index:
            raise TrialFunctionError(f"{trial_fn_name(trial_fn)}: result for trial {spec.index} is "
                                     f"{type(res).__name__} with index {getattr(res, 'index', None)!r}")
        try:
            check_metrics(res.metrics, where=f"{trial_fn_name(trial_fn)}, trial {spec.index}")
        except ValueError as exc:
            raise TrialFunctionError(str(exc)) from None
    return results


def to_stored(campaign: Campaign, res: TrialResult) -> StoredTrial:
    """Margins and verdict of one result, ready for the store."""
    m = margins(res.metrics, campaign.requirements)
    return StoredTrial(index=int(res.index), root_seed=campaign.seed, params=dict(res.params),
                       metrics=dict(res.metrics), margins=m, passed=trial_passed(m),
                       series=res.series if campaign.store_series else None)


def _progress(campaign, initial, enabled):
    from tqdm import tqdm
    return tqdm(total=campaign.trials, initial=initial, unit="trial", desc=campaign.name, file=sys.stderr,
                disable=not enabled, dynamic_ncols=True, smoothing=0.1)


def run_campaign(campaign: Campaign, trial_fn, *, store: TrialStore, workers: int | None = None,
                 scheduler=None, progress: bool = True) -> RunReport:
    """Simulate every trial of ``campaign`` not yet in ``store``, storing each chunk as it finishes.

    ``workers``: processes of the local pool (default: the CPU count, at most one
    per chunk; 1 = run in this process).  ``scheduler``: a Dask scheduler address
    or ``distributed.Client``; then ``workers`` is ignored.
    """
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise InputError(f"workers = {workers!r}: must be an integer >= 1")
    t0 = time.perf_counter()
    before = store.done()
    before_n = sum(1 for i in before if i < campaign.trials)
    chunks = plan_chunks(campaign.trials, campaign.batch, before)
    if scheduler is not None:
        backend, nworkers = Backend.DASK, 0
    else:
        nworkers = min(workers or os.cpu_count() or 1, max(1, len(chunks)))
        backend = Backend.INLINE if nworkers == 1 else Backend.PROCESS
    ref = trial_fn if backend is Backend.INLINE else _portable(trial_fn)
    simulated = 0

    def finish(results):
        nonlocal simulated
        store.put([to_stored(campaign, r) for r in results])
        simulated += len(results)
        bar.update(len(results))

    bar = _progress(campaign, before_n, progress)
    try:
        if not chunks:
            pass
        elif backend is Backend.INLINE:
            context = prepare_context(ref, campaign)
            for idx in chunks:
                finish(run_chunk(ref, campaign, idx, context))
        elif backend is Backend.PROCESS:
            ctx = multiprocessing.get_context("spawn")
            with ProcessPoolExecutor(max_workers=nworkers, mp_context=ctx) as pool:
                # The workers start and import while this process prepares the context.
                warm = [pool.submit(_import_trial_fn, ref) for _ in range(nworkers)]
                context = prepare_context(ref, campaign)
                for fut in warm:
                    fut.result()
                pending = {pool.submit(run_chunk, ref, campaign, idx, context) for idx in chunks}
                try:
                    while pending:
                        finished, pending = wait(pending, return_when=FIRST_COMPLETED)
                        for fut in finished:
                            finish(fut.result())
                except BaseException:
                    # keep what is committed; do not wait for the queue behind the trials in flight
                    pool.shutdown(wait=False, cancel_futures=True)
                    raise
        else:
            nworkers = _run_dask(scheduler, ref, campaign, chunks, finish)
    finally:
        bar.close()
    return RunReport(trials=campaign.trials, stored_before=before_n, simulated=simulated,
                     elapsed_s=time.perf_counter() - t0, backend=backend, workers=nworkers)


def _run_dask(scheduler, ref, campaign, chunks, finish) -> int:
    from distributed import Client, as_completed
    own = not isinstance(scheduler, Client)
    try:
        client = Client(scheduler) if own else scheduler
    except (OSError, TimeoutError, ValueError) as exc:
        raise InputError(f"--scheduler {scheduler!r}: cannot connect: {exc}") from None
    try:
        nworkers = len(client.scheduler_info().get("workers", {}))
        context = prepare_context(ref, campaign)
        if context is not None:
            context = client.scatter(context, broadcast=True)   # sent once per worker, not once per chunk
        futures = [client.submit(run_chunk, ref, campaign, idx, context, pure=False) for idx in chunks]
        try:
            for fut in as_completed(futures):
                finish(fut.result())
        except BaseException:
            client.cancel(futures)
            raise
    finally:
        if own:
            client.close()
    return nworkers
