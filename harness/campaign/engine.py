"""The distributed engine: Dask (dask.distributed).

Default: an embedded ``LocalCluster`` on 127.0.0.1 with one single-threaded worker process per
core (or ``--workers N``), no dashboard. ``--scheduler tcp://host:port`` (or a scheduler file)
uses an existing cluster whose workers were started with ``dask worker``; they need this
repository's Python environment (see harness/campaign/worker.py), not a shared filesystem.
``--scheduler tls://host:port`` with ``--tls-ca-file``, ``--tls-cert`` and ``--tls-key`` (or
Dask's distributed.comm.tls configuration) connects with mutual TLS: the client's certificate
signed by the cluster's CA, the scheduler's checked against that CA, encryption required.

Tasks are submitted with ``pure=False`` and a key naming the campaign's digest and the sample;
a worker that dies mid-task has its task rescheduled by the scheduler on another worker (or, if
the scheduler gives the task up, map_tasks submits it again), and the client receives each
task's result once. The client alone writes OUT.
"""
from __future__ import annotations

import os
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Callable, Iterator, TextIO

from harness.campaign.spec import CampaignError


@dataclass(frozen=True)
class Tls:
    """The client's TLS files for a ``tls://`` scheduler (Dask's --tls-ca-file, --tls-cert,
    --tls-key): the CA that signed the scheduler's and workers' certificates, and the client's
    own certificate and key (one PEM file may hold both)."""

    ca_file: str
    cert: str
    key: str | None = None

    def security(self) -> Any:
        from distributed.security import Security
        return Security(tls_ca_file=self.ca_file, tls_client_cert=self.cert, tls_client_key=self.key or None,
                        require_encryption=True)


def security(scheduler: str | None, tls: Tls | None) -> Any:
    """The Security of the connection to `scheduler` (CampaignError, one line, when the files or
    the address's protocol do not fit): ``tls`` given: its files, encryption required; else
    Dask's configuration (distributed.comm.tls.*: a ``tls://`` scheduler then needs its
    ca-file and client certificate there)."""
    from distributed.security import Security
    if tls is None:
        sec = Security()
        if scheduler and scheduler.startswith("tls://") and not (sec.tls_ca_file and sec.tls_client_cert):
            raise CampaignError(f"--scheduler {scheduler}: a TLS scheduler needs --tls-ca-file and --tls-cert "
                                "(and --tls-key), or Dask's distributed.comm.tls configuration")
        return sec
    if not scheduler:
        raise CampaignError("--tls-ca-file/--tls-cert/--tls-key are for --scheduler tls://... (the local cluster "
                            "is on 127.0.0.1 and unencrypted)")
    if not scheduler.endswith(".json") and not scheduler.startswith("tls://"):
        raise CampaignError(f"--scheduler {scheduler}: with TLS certificates the address is tls://host:port")
    for opt, path in (("--tls-ca-file", tls.ca_file), ("--tls-cert", tls.cert), ("--tls-key", tls.key)):
        if path is not None and not os.path.isfile(path):
            raise CampaignError(f"{opt} {path}: no such file")
    try:
        return tls.security()
    except (OSError, ValueError) as exc:   # ssl.SSLError is an OSError
        raise CampaignError(f"TLS files unusable ({exc})") from None


@contextmanager
def client(scheduler: str | None, workers: int, tls: Tls | None = None) -> Iterator[Any]:
    """A dask.distributed Client: of a new LocalCluster, or connected to ``scheduler`` (over TLS
    with ``tls``, or as Dask's configuration says)."""
    import logging
    from distributed import Client, LocalCluster
    for name in ("distributed", "distributed.worker", "distributed.nanny", "distributed.scheduler"):
        logging.getLogger(name).setLevel(logging.ERROR)
    cluster = None
    try:
        if scheduler:
            sec = security(scheduler, tls)
            try:
                if scheduler.endswith(".json"):
                    c = Client(scheduler_file=scheduler, security=sec)   # timeout: distributed.comm.timeouts.connect
                else:
                    c = Client(scheduler, security=sec)
            except (OSError, TimeoutError, ValueError) as exc:
                raise CampaignError(f"--scheduler {scheduler}: cannot connect ({one_line(exc)})") from None
        else:
            security(None, tls)
            # the scheduler's HTTP server on a free port of 127.0.0.1, no dashboard (its default
            # port 8787, when taken, made distributed warn on stderr)
            cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                                   dashboard_address="127.0.0.1:0", scheduler_kwargs={"dashboard": False},
                                   silence_logs=40, worker_dashboard_address=None)
            c = Client(cluster)
        try:
            yield c
        finally:
            c.close(timeout=10)
    finally:
        if cluster is not None:
            cluster.close(timeout=10)


def one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split())[:300]


class Bar:
    """Runs done of runs to do, rate and time left, on stderr (redrawn in place on a terminal;
    one line every 10 s otherwise, with enabled=True)."""

    def __init__(self, total: int, already: int, enabled: bool | None = None, stream: TextIO | None = None) -> None:
        self.stream = stream or sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.enabled = self.tty if enabled is None else enabled
        self.total, self.already, self.done = max(1, total), already, 0
        self.t0, self.last = time.perf_counter(), 0.0

    def add(self, n: int = 1) -> None:
        self.done += n
        self.draw()

    def text(self) -> str:
        el = time.perf_counter() - self.t0
        have = self.already + self.done
        rate = self.done / el if el > 0 else 0.0
        todo = self.total - have
        left = f"{todo / rate:6.0f} s" if rate > 0 else "     ?"
        bar = "#" * int(24 * have / self.total)
        return f"runs {have}/{self.total} [{bar:<24}] {rate:6.1f} runs/s  elapsed {el:6.0f} s  left {left}"

    def draw(self, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if self.tty and (force or now - self.last >= 0.2):
            self.stream.write("\r" + self.text())
            self.stream.flush()
            self.last = now
        elif not self.tty and (force or now - self.last >= 10.0):
            self.stream.write(self.text() + "\n")
            self.stream.flush()
            self.last = now

    def close(self) -> None:
        if self.enabled:
            self.draw(force=True)
            if self.tty:
                self.stream.write("\n")
                self.stream.flush()


RESUBMITS = 3   # times a task lost with its worker is submitted again (each under a new key)


def map_tasks(c: Any, fn: Callable[..., Any], tasks: list[Any], shared: tuple[Any, ...], key: Callable[[Any], str],
              on_result: Callable[[Any, Any], None]) -> None:
    """fn(task, *shared) for every task on the cluster; on_result(task, result) as they finish
    (in this process). shared: scattered once to every worker.

    A worker that dies usually has its tasks rescheduled by the scheduler (retries=2). When the
    scheduler instead gives a task up (the client's future cancelled, "already forgotten", seen
    when a worker is killed just as its result was ready; or KilledWorker), the task is
    submitted again under a new key, RESUBMITS times at most, with the shared data scattered
    again (once per loss): tasks are pure functions of their arguments and on_result runs once
    per task, so nothing is lost or written twice."""
    from distributed import KilledWorker, as_completed
    from distributed.client import FutureCancelledError
    if not tasks:
        return
    # the shared data, scattered again (a new generation) when a task was given up: the workers
    # that held it may be gone with it ("lost dependencies": the scatter reached only the
    # workers connected at that moment, and the one that was killed held the only copy)
    scattered: list[Any] = [c.scatter(x, broadcast=True, hash=False) for x in shared]
    generation = 0
    futures: dict[Any, tuple[Any, int, int]] = {}

    def submit(t: Any, attempt: int) -> Any:
        k = key(t) if attempt == 0 else f"{key(t)}-again{attempt}"
        f = c.submit(fn, t, *scattered, key=k, pure=False, retries=2)
        futures[f] = (t, attempt, generation)
        return f

    for t in tasks:
        submit(t, 0)
    ac = as_completed(list(futures))
    try:
        for f in ac:
            t, attempt, gen = futures.pop(f)
            try:
                res = f.result()
            except (FutureCancelledError, KilledWorker):
                if attempt >= RESUBMITS:
                    raise
                if gen == generation:
                    scattered = [c.scatter(x, broadcast=True, hash=False) for x in shared]
                    generation += 1
                ac.add(submit(t, attempt + 1))
                continue
            finally:
                f.release()
            on_result(t, res)
    except BaseException:
        c.cancel(list(futures), force=True)
        raise
