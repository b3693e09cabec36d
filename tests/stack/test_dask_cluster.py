"""Flights on a real Dask distributed cluster (a scheduler and two one-thread worker processes on this
machine) come back in the order they were given and equal the local process pool's, seed for seed:
`bench paper` and a `bench nlos` cell through the Python entry points, and `bench paper` through
the command line with --scheduler. A worker that cannot load uwbquad, or a scheduler with no
worker, is one clear error before anything flies."""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from uwbquad.app.cli import main
from uwbquad.bench import executors, nlos, paper
from uwbquad.bench.executors import ClusterError, DaskCluster, dask_client
from uwbquad.bench.montecarlo import Flight, Outcome, Transport, run_flights
from uwbquad.bench.paper import json_safe
from uwbquad.common.config import StackConfig

distributed = pytest.importorskip("distributed")

pytestmark = pytest.mark.slow

# Where a flight ran, and how long it took, are the only things allowed to differ.
_TIMES = ("wall_s", "cpu_s", "timing", "versions", "jobs", "deterministic_timing")


@pytest.fixture(scope="module")
def cluster() -> Iterator[Any]:
    lc = distributed.LocalCluster(n_workers=2, processes=True, threads_per_worker=1, dashboard_address=":0",
                                  scheduler_port=0)
    try:
        yield lc
    finally:
        lc.close()


@pytest.fixture
def on_cluster(cluster: Any) -> Iterator[DaskCluster]:
    with dask_client(cluster.scheduler_address, 0) as ex:
        yield ex


def _without_times(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _without_times(v) for k, v in x.items() if k not in _TIMES}
    if isinstance(x, list):
        return [_without_times(v) for v in x]
    return x


def _same(a: Outcome, b: Outcome) -> bool:
    same_series = (a.series is None and b.series is None) or (
        a.series is not None and b.series is not None and np.array_equal(a.series, b.series, equal_nan=True))
    return (a.key, a.seed, a.summary, a.after_occlusion, a.dropped, a.error) == (
        b.key, b.seed, b.summary, b.after_occlusion, b.dropped, b.error) and same_series


def test_the_cluster_returns_flights_in_the_order_given_not_the_order_they_finish(on_cluster: DaskCluster) -> None:
    assert on_cluster.workers == 2
    base = StackConfig()
    # A long flight first: the short ones after it finish before it on the other worker.
    flights = [Flight(("order", str(i)), replace(base, seed=10 + i), s, keep_series=True)
               for i, s in enumerate((6.0, 1.0, 1.0, 1.0))]
    remote = run_flights(flights, executor=on_cluster, progress=False)
    local = run_flights(flights, jobs=2, progress=False)
    assert [(o.key, o.seed) for o in remote] == [(f.key, f.cfg.seed) for f in flights]
    assert all(_same(r, h) for r, h in zip(remote, local, strict=True))


def test_bench_paper_on_the_cluster_equals_the_local_pool(on_cluster: DaskCluster) -> None:
    args: dict[str, Any] = {"seconds": 3.0, "progress": False}
    local = paper.run_paper(2, Transport.DETERMINISTIC, False, None, 2, **args)
    remote = paper.run_paper(2, Transport.DETERMINISTIC, False, None, on_cluster.workers, executor=on_cluster,
                             **args)
    assert remote.timing.where == f"Dask cluster at {on_cluster.address}"
    assert local.timing.where == "local process pool"
    assert _without_times(json_safe(paper.results_json(remote))) == _without_times(
        json_safe(paper.results_json(local)))
    assert [(r.scenario, r.seed) for r in remote.representatives] == [(r.scenario, r.seed)
                                                                      for r in local.representatives]


def test_a_bench_nlos_cell_on_the_cluster_equals_the_local_pool(on_cluster: DaskCluster, tmp_path: Path) -> None:
    local = nlos.run(StackConfig(), [0, 1], 4.0, jobs=2, out=tmp_path / "local", only=["los"], progress=False)
    remote = nlos.run(StackConfig(), [0, 1], 4.0, jobs=on_cluster.workers, out=tmp_path / "cluster", only=["los"],
                      progress=False, executor=on_cluster)
    assert remote["timing"]["where"] == on_cluster.where
    assert json_safe(remote["cells"]) == json_safe(local["cells"])
    assert json_safe(remote["goals"]) == json_safe(local["goals"])


def test_the_command_line_flies_bench_paper_on_the_scheduler_it_names(cluster: Any, tmp_path: Path,
                                                                       capsys: pytest.CaptureFixture[str]) -> None:
    common = ["bench", "paper", "--seeds", "2", "--seconds", "3"]
    assert main([*common, "--scheduler", cluster.scheduler_address, "--out", str(tmp_path / "cluster")]) == 0
    printed = capsys.readouterr().out
    assert f"2 worker(s) of the Dask cluster at {cluster.scheduler_address}" in printed
    assert main([*common, "--executor", "local", "--jobs", "2", "--out", str(tmp_path / "local")]) == 0
    remote = json.loads((tmp_path / "cluster" / "results.json").read_text())
    local = json.loads((tmp_path / "local" / "results.json").read_text())
    assert remote["timing"]["where"] == f"Dask cluster at {cluster.scheduler_address}"
    assert _without_times(remote) == _without_times(local)


def test_a_worker_that_cannot_load_uwbquad_is_named_before_anything_flies(tmp_path: Path) -> None:
    hide = tmp_path / "hide_uwbquad.py"  # run by the worker at start: `import uwbquad` then fails there
    hide.write_text(
        "import sys\n\n\n"
        "class _Hide:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name == 'uwbquad' or name.startswith('uwbquad.'):\n"
        "            raise ModuleNotFoundError(f'No module named {name!r}')\n\n\n"
        "sys.meta_path.insert(0, _Hide())\n")
    lc = distributed.LocalCluster(n_workers=1, processes=True, threads_per_worker=1, dashboard_address=":0",
                                  scheduler_port=0, preload=[str(hide)])
    try:
        worker = next(iter(lc.scheduler_info["workers"]))
        with pytest.raises(ClusterError, match=f"worker {worker} cannot load uwbquad") as err, \
                dask_client(lc.scheduler_address, 0):
            pass
        assert lc.scheduler_address in str(err.value) and "No module named 'uwbquad'" in str(err.value)
    finally:
        lc.close()


def test_a_scheduler_without_workers_is_one_line_saying_how_to_start_them(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setattr(executors, "CONNECT_TIMEOUT", 1.0)
    lc = distributed.LocalCluster(n_workers=0, processes=True, dashboard_address=":0", scheduler_port=0)
    try:
        assert main(["bench", "nlos", "--seeds", "2", "--seconds", "1", "--scheduler", lc.scheduler_address,
                     "--out", str(tmp_path)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1
        assert f"the Dask scheduler at {lc.scheduler_address} has no workers after 1 s" in err[0]
        assert f"dask worker {lc.scheduler_address} --nworkers N --nthreads 1" in err[0]
    finally:
        lc.close()
