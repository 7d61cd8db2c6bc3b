"""Running the cases of a scenario: serially or in parallel on the available cores, with progress.

Parallel runs use ``multiprocessing`` with the *fork* start method, right after planning: the
parent then holds no FMU instance (planning frees every instance it made; the binaries stay
loaded, harness/system/fmu.py, and their code is all that crosses the fork: our FMUs keep no
global state) and runs no thread of its own (the caller's
on_started hook, e.g. the checks' warm-up, starts after the fork). Every worker loads and
instantiates its own FMUs. (Fork, not spawn: a spawned worker first re-imports numpy, fmpy and
the harness, about 0.2 s each, which was a tenth of a Newton paper run.) Cases are handed out
longest first (most steps) so the cores finish together.
Each worker writes its case's CSV itself (atomically) and returns the summary entry (and, when
asked, the recorded rows, so that the checks start without reading the CSVs back); the parent
writes summary.json once every case has finished. A case computes exactly the same numbers in a
worker as in the parent process (same code, same FMU binary): the results are bitwise equal.

Progress (stderr): a bar with percent of all steps, rate and time left, redrawn in place when
stderr is a terminal; with ``--progress`` and no terminal, one line every 10 s. Ctrl-C stops the
workers (the pool is terminated) and raises Interrupted naming the cases that finished.
"""
from __future__ import annotations

import multiprocessing as mp
import os
import queue as queue_mod
import signal
import time
from typing import Any, Callable

from harness import coupling
from harness.execution.case import run_case
from harness.observe.progress import Progress
from harness.system.errors import MasterError, RunError
from harness.system.plan import CasePlan


class Interrupted(Exception):
    """Ctrl-C during a sweep; .finished and .unfinished are case names."""

    def __init__(self, finished: list[str], unfinished: list[str]) -> None:
        self.finished, self.unfinished = finished, unfinished
        super().__init__(f"interrupted: finished {', '.join(finished) or 'no case'}; "
                         f"not finished {', '.join(unfinished) or 'none'} (no summary.json written)")


def available_cores() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


# ------------------------------------------------------------------------------------ workers

_QUEUE: Any = None
_OWNER: Any = None   # shared memory: the pid of the worker running each plan index (0: none yet)


def _worker_init(q: Any, owner: Any) -> None:
    global _QUEUE, _OWNER
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C and terminates us
    _QUEUE, _OWNER = q, owner


def _worker_run(plan: CasePlan, keep_rows: bool) -> tuple[dict[str, Any], Any, int]:
    """(summary, rows, the steps not yet reported): the last steps travel with the result, which
    can reach the parent before the progress queue's feeder thread has sent a put."""
    _OWNER[plan.index] = os.getpid()   # at once, not through a queue: the parent can tell when we die
    pending = [0]
    last = [time.perf_counter()]

    def progress(steps: int) -> None:
        pending[0] += steps
        now = time.perf_counter()
        if now - last[0] >= 0.2:
            _QUEUE.put((plan.index, pending[0]))
            pending[0] = 0
            last[0] = now

    kept: dict[str, Any] | None = {} if keep_rows else None
    try:
        out = run_case(plan, progress, kept) if keep_rows else run_case(plan, progress)
    except MasterError:
        raise
    except Exception as exc:  # anything else: one picklable line
        raise RunError(f"{plan.name}: {type(exc).__name__}: {exc}") from None
    return out, (kept or {}).get(plan.name), pending[0]


def run_sweep(plans: list[CasePlan], jobs: int = 1, progress: bool | None = None,
              on_case_done: Callable[[dict[str, Any]], None] | None = None,
              on_started: Callable[[], None] | None = None,
              rows: dict[str, Any] | None = None) -> list[dict[str, Any]]:
    """Run every plan; the summary entries in plan order. jobs > 1: in parallel worker processes.
    on_started: called once the workers exist (after the fork; before the first case when serial);
    rows: a mapping that gets each case's recorded rows by name (what its CSV holds), so that the
    checks need not read the CSVs back."""
    prog = Progress(sum(p.n_steps for p in plans), len(plans), progress,
                    fixed_steps=all(coupling.scheme(p.coupling).fixed_steps for p in plans))
    results: dict[int, dict[str, Any]] = {}
    jobs = max(1, min(jobs, len(plans)))
    try:
        if jobs == 1:
            if on_started:
                on_started()
            for p in plans:
                try:
                    results[p.index] = run_case(p, prog.add, rows) if rows is not None else run_case(p, prog.add)
                except KeyboardInterrupt:
                    raise Interrupted([plans_by(plans, i).name for i in sorted(results)],
                                      [q.name for q in plans if q.index not in results]) from None
                prog.case_done(p.name, results[p.index]["wall_s"])
                if on_case_done:
                    on_case_done(results[p.index])
        else:
            _run_parallel(plans, jobs, prog, results, on_case_done, on_started, rows)
    finally:
        prog.close()
    return [results[p.index] for p in plans]


DEATH_GRACE_S = 2.0   # how long a task whose worker is gone may still deliver its result


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def dead_worker(pending: dict[int, Any], owner: Any, plans: list[CasePlan]) -> None:
    """RunError when the worker of a pending case is gone (killed, or crashed in the FMU's
    code) and its result does not arrive within DEATH_GRACE_S: multiprocessing's pool would
    replace the worker and wait for the lost task for ever. (The pool reaps a dead worker
    within about 0.1 s; until then its pid still answers.)"""
    for i, a in pending.items():
        pid = owner[i]
        if pid and not a.ready() and not _alive(pid):
            a.wait(DEATH_GRACE_S)
            if not a.ready():
                raise RunError(f"{plans_by(plans, i).name}: its worker process (pid {pid}) died before the "
                               "case finished (killed, or a crash in an FMU)")


def plans_by(plans: list[CasePlan], index: int) -> CasePlan:
    return next(p for p in plans if p.index == index)


def _run_parallel(plans: list[CasePlan], jobs: int, prog: Progress, results: dict[int, dict[str, Any]],
                  on_case_done: Callable[[dict[str, Any]], None] | None,
                  on_started: Callable[[], None] | None = None, rows: dict[str, Any] | None = None) -> None:
    ctx = mp.get_context("fork")
    q = ctx.Queue()
    owner = ctx.RawArray("q", max(p.index for p in plans) + 1)
    pool = ctx.Pool(processes=jobs, initializer=_worker_init, initargs=(q, owner))
    pending: dict[int, Any] = {}
    try:
        if on_started:
            on_started()
        order = sorted(plans, key=lambda p: -p.n_steps)
        # a finished task wakes the loop at once (the pool's result thread calls back), not at
        # the next poll of the progress queue
        done: queue_mod.SimpleQueue = queue_mod.SimpleQueue()

        def signal_done(i: int) -> Callable[[Any], None]:
            return lambda _: done.put(i)

        pending = {p.index: pool.apply_async(_worker_run, (p, rows is not None), callback=signal_done(p.index),
                                             error_callback=signal_done(p.index)) for p in order}
        pool.close()
        while pending:
            finished = set()
            try:
                finished.add(done.get(timeout=0.1))
                while True:
                    finished.add(done.get_nowait())
            except queue_mod.Empty:
                pass
            try:
                while True:
                    _, steps = q.get_nowait()
                    prog.add(steps)
            except queue_mod.Empty:
                pass
            # (the callback runs just before the result is marked ready: get() waits for that)
            for i in [i for i, a in pending.items() if i in finished or a.ready()]:
                a = pending.pop(i)
                out, got, rest = a.get()  # re-raises the worker's exception
                prog.add(rest)
                results[i] = out
                if rows is not None:
                    rows[out["name"]] = got
                prog.case_done(out["name"], out["wall_s"])
                if on_case_done:
                    on_case_done(out)
            dead_worker(pending, owner, plans)
        pool.join()
        try:   # the workers have exited: every put has arrived
            while True:
                prog.add(q.get_nowait()[1])
        except queue_mod.Empty:
            pass
    except KeyboardInterrupt:
        # a case whose worker has already returned is finished, even if not yet collected
        for i, a in list(pending.items()):
            if a.ready() and a.successful():
                results[i] = a.get()[0]
        pool.terminate()
        pool.join()
        raise Interrupted([plans_by(plans, i).name for i in sorted(results)],
                          [p.name for p in plans if p.index not in results]) from None
    except BaseException:
        pool.terminate()
        pool.join()
        raise
    finally:
        q.close()
