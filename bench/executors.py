"""Where a benchmark's flights run: this machine's process pool (`LocalPool`) or a Dask distributed
cluster (`DaskCluster`), behind one `Executor` interface that `montecarlo.run_flights` uses for
`bench paper`, `bench sigma` and `bench nlos`.

Every executor returns results in the order of the items it was given (seed order), never in
completion order, and runs the same top-level function on the same picklable items, so a flight's
Outcome does not depend on where it flew. `dask.distributed` is optional (`pip install
'uwbquad[cluster]'`); it is imported only when a Dask executor is opened.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import importlib.util
import logging
import multiprocessing
import os
import re
import sys
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from contextlib import contextmanager
from enum import StrEnum
from pathlib import Path
from typing import Any, Protocol, TypeVar

from uwbquad.common.errors import ConfigError, UwbquadError

log = logging.getLogger(__name__)

T = TypeVar("T")
R = TypeVar("R")

INSTALL_HINT = "pip install 'uwbquad[cluster]' (or: pip install 'dask[distributed]>=2025.1,<2027')"
CONNECT_TIMEOUT = 10.0  # s to reach the scheduler and for it to have a worker, before giving up
DEFAULT_SCHEDULER_PORT = 8786
# The distributions a flight's numbers depend on: a worker must have the same versions as this machine.
RESULT_DISTRIBUTIONS = ("uwbquad", "numpy", "scipy", "control", "eclipse-zenoh", "msgspec")
_ADDRESS = re.compile(r"^(tcp|tls)://(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9.\-_]+):(\d{1,5})$")


class ExecutorKind(StrEnum):
    """`--executor`: this machine's process pool, or a Dask distributed cluster."""

    LOCAL = "local"
    DASK = "dask"


class ClusterError(UwbquadError):
    """The Dask cluster cannot run the flights: not reachable, no workers, workers without this
    uwbquad, or lost during the run. The message names the scheduler's address."""


class Executor(Protocol):
    """Runs fn over items, results in the order of items; `done` is called as each one finishes."""

    @property
    def workers(self) -> int:
        """How many flights run at once (reported as the run's jobs)."""
        ...

    @property
    def where(self) -> str:
        """A few words for the report: "local process pool", "Dask cluster at tcp://..."."""
        ...

    def map(self, fn: Callable[[T], R], items: Sequence[T],
            done: Callable[[R], None] | None = None) -> list[R]: ...


def default_jobs() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def _init_worker(level: int) -> None:
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(processName)s %(name)s: %(message)s")


class LocalPool:
    """`workers` spawned processes on this machine (in this process when 1, or for one item)."""

    where = "local process pool"

    def __init__(self, workers: int) -> None:
        if workers < 1:
            raise ConfigError(f"jobs must be >= 1, got {workers}")
        self._workers = workers

    @property
    def workers(self) -> int:
        return self._workers

    def map(self, fn: Callable[[T], R], items: Sequence[T],
            done: Callable[[R], None] | None = None) -> list[R]:
        out: list[Any] = [None] * len(items)
        if self.workers == 1 or len(items) <= 1:
            for i, item in enumerate(items):
                out[i] = fn(item)
                if done:
                    done(out[i])
            return out
        ctx = multiprocessing.get_context("spawn")  # no fork: zenoh sessions and threads do not survive it
        with ProcessPoolExecutor(max_workers=min(self.workers, len(items)), mp_context=ctx, initializer=_init_worker,
                                 initargs=(logging.getLogger().getEffectiveLevel(),)) as pool:
            futures: dict[Future[R], int] = {pool.submit(fn, item): i for i, item in enumerate(items)}
            for fut in as_completed(futures):
                out[futures[fut]] = fut.result()
                if done:
                    done(out[futures[fut]])
        return out


def check_scheduler_address(address: str) -> str:
    """`address` if it reads tcp://HOST:PORT (or tls://); ConfigError naming it otherwise."""
    m = _ADDRESS.match(address.strip())
    if m is None or not 1 <= int(m.group(3)) <= 65535:
        raise ConfigError(f"--scheduler {address!r} is not a Dask scheduler address tcp://HOST:PORT "
                          f"(the scheduler listens on {DEFAULT_SCHEDULER_PORT} unless told otherwise)")
    return address.strip()


def source_fingerprint() -> str:
    """SHA-256 (first 16 hex digits) of the installed uwbquad's Python sources, by path within the
    package: two installs with the same number fly the same code only if these agree."""
    spec = importlib.util.find_spec("uwbquad")
    roots = [Path(p) for p in (spec.submodule_search_locations or [])] if spec else []
    h = hashlib.sha256()
    for root in roots:
        for path in sorted(root.rglob("*.py")):
            if "__pycache__" in path.parts:
                continue
            h.update(str(path.relative_to(root)).encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()[:16]


def environment() -> dict[str, str]:
    """What a flight's numbers depend on in this process: the Python version (major.minor), the
    RESULT_DISTRIBUTIONS' versions and uwbquad's source fingerprint. Run on each worker too."""
    out = {"python": ".".join(map(str, sys.version_info[:2])), "uwbquad sources": source_fingerprint()}
    for dist in RESULT_DISTRIBUTIONS:
        try:
            out[dist] = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            out[dist] = "not installed"
    return out


def environment_mismatches(here: dict[str, str], workers: dict[str, Any]) -> list[str]:
    """One line per worker whose environment differs from `here` (a worker's entry may be the
    exception its check raised)."""
    problems = []
    for addr, theirs in sorted(workers.items()):
        if isinstance(theirs, BaseException):
            problems.append(f"worker {addr} cannot load uwbquad: {_one_line(theirs)}")
            continue
        diff = [f"{k} {theirs.get(k, 'not installed')} (here {v})" for k, v in here.items() if theirs.get(k) != v]
        if diff:
            problems.append(f"worker {addr} has " + ", ".join(diff))
    return problems


class DaskCluster:
    """Flights on the workers of a Dask distributed scheduler, through an open `distributed.Client`.
    Each flight is one task (`pure=False`: a retried task is flown again, never taken from a cache);
    results come back as they finish and are put in item order. The workers are checked against
    this machine (check_workers) before each batch, so one that joined since is checked too."""

    def __init__(self, client: Any, address: str) -> None:
        self.client = client
        self.address = address

    @property
    def workers(self) -> int:
        """The worker threads the scheduler has now (workers may come and go during a run)."""
        return max(1, sum(int(n) for n in self.client.nthreads().values()))

    @property
    def where(self) -> str:
        return f"Dask cluster at {self.address}"

    def map(self, fn: Callable[[T], R], items: Sequence[T],
            done: Callable[[R], None] | None = None) -> list[R]:
        from distributed import as_completed as dask_as_completed

        if not items:
            return []
        check_workers(self.client, self.address)
        out: list[Any] = [None] * len(items)
        futures = self.client.map(fn, list(items), pure=False)
        index = {f.key: i for i, f in enumerate(futures)}
        try:
            for fut in dask_as_completed(futures):
                try:
                    result = fut.result()
                except (OSError, _killed_worker()) as exc:
                    raise ClusterError(f"the Dask cluster at {self.address} lost the run: "
                                       f"{type(exc).__name__}: {_one_line(exc)}") from None
                out[index[fut.key]] = result
                if done:
                    done(result)
        finally:
            self.client.cancel(futures)
        return out


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def _killed_worker() -> type[BaseException]:
    from distributed.scheduler import KilledWorker

    return KilledWorker


def _import_distributed() -> Any:
    try:
        import distributed
    except ImportError:
        raise ConfigError(f"--executor dask needs dask.distributed, which is not installed: {INSTALL_HINT}") from None
    return distributed


def check_workers(client: Any, address: str) -> None:
    """ClusterError naming each worker that lacks uwbquad or whose environment differs from this
    machine's (versions, uwbquad's sources): its flights would not be the ones flown here."""
    # First with the standard library only: a worker without uwbquad cannot unpickle uwbquad's functions.
    installed = client.run(importlib.metadata.version, "uwbquad", on_error="return")
    missing = {a: v for a, v in installed.items() if isinstance(v, BaseException)}
    if missing:
        raise ClusterError(f"the Dask cluster at {address}: uwbquad is not installed on worker(s) "
                           f"{', '.join(sorted(missing))}; install this uwbquad ({environment()['uwbquad']}) "
                           "on every worker machine")
    problems = environment_mismatches(environment(), client.run(environment, on_error="return"))
    if problems:
        raise ClusterError(f"the Dask cluster at {address} does not fly what this machine flies: "
                           + "; ".join(problems) + "; install the same uwbquad and packages on every worker")


@contextmanager
def dask_client(address: str | None, local_workers: int) -> Iterator[DaskCluster]:
    """A DaskCluster on the scheduler at `address`, or on a LocalCluster of `local_workers`
    one-thread processes started here when None; closed (and the LocalCluster stopped) on exit."""
    distributed = _import_distributed()
    if logging.getLogger().getEffectiveLevel() > logging.DEBUG:  # the cluster's own chatter is for debugging
        logging.getLogger("distributed").setLevel(logging.WARNING)
    cluster = None
    if address is None:
        cluster = distributed.LocalCluster(n_workers=local_workers, threads_per_worker=1, processes=True,
                                           dashboard_address=":0", scheduler_port=0)
        target: Any = cluster
        address = str(cluster.scheduler_address)
    else:
        target = check_scheduler_address(address)
    try:
        try:
            # Results come through the scheduler: this machine needs to reach its port only.
            client = distributed.Client(target, timeout=CONNECT_TIMEOUT, direct_to_workers=False)
        except OSError as exc:  # refused, no such host, or no answer: dask retries until the timeout
            raise ClusterError(f"cannot reach a Dask scheduler at {address} within {CONNECT_TIMEOUT:g} s "
                               f"({_one_line(exc)})") from None
        except Exception as exc:  # something answered, not in Dask's protocol (its bytes read as a frame length)
            log.debug("the reply from %s: %s: %s", address, type(exc).__name__, exc)
            raise ClusterError(f"what answers at {address} is not a Dask scheduler "
                               "(it does not speak Dask's protocol)") from None
        try:
            try:
                client.wait_for_workers(1, timeout=CONNECT_TIMEOUT)
            except TimeoutError:
                raise ClusterError(f"the Dask scheduler at {address} has no workers after {CONNECT_TIMEOUT:g} s: "
                                   f"start some with `dask worker {address} --nworkers N --nthreads 1`") from None
            check_workers(client, address)  # before anything flies, so a bad worker costs no flight
            ex = DaskCluster(client, address)
            log.info("flights run on %s: %d worker thread(s)", ex.where, ex.workers)
            yield ex
        finally:
            client.close()
    finally:
        if cluster is not None:
            cluster.close()


@contextmanager
def open_executor(kind: str | None, scheduler: str | None, jobs: int | None) -> Iterator[Executor]:
    """The executor `--executor`, `--scheduler` and `--jobs` name: the local pool of `jobs` processes
    (default one per core), the scheduler at `scheduler` (implies dask; its workers set how many
    flights run at once, so `jobs` is refused), or with dask and no scheduler a LocalCluster of
    `jobs` processes started here."""
    if scheduler is not None:
        if kind == ExecutorKind.LOCAL:
            raise ConfigError("--scheduler names a Dask scheduler: it needs --executor dask, not local")
        kind = ExecutorKind.DASK
        check_scheduler_address(scheduler)
        if jobs is not None:
            raise ConfigError("--jobs sets this machine's processes; a cluster's are set by its workers "
                              "(dask worker --nworkers N)")
    kind = ExecutorKind(kind or ExecutorKind.LOCAL)
    n = jobs if jobs is not None else default_jobs()
    if kind == ExecutorKind.LOCAL:
        yield LocalPool(n)
        return
    with dask_client(scheduler, n) as ex:
        yield ex
