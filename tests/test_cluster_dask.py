"""Column analyses on Dask distributed, for real: a `LocalCluster` of 2 worker processes (one
thread each) for this module. A smoke dataset built there is bit for bit the local pool's (OpenSees's
last bits depend on each process's earlier analyses, so larger builds, local ones included, may
differ in a float32 ulp here and there: README "Beyond one machine"); an
interrupted build resumes from its parts, running only what is missing; statuses and time limits
are the local pool's; a worker process killed mid-analysis costs nothing but a rerun."""

from __future__ import annotations

import os
import signal

import h5py
import numpy as np
import pytest

distributed = pytest.importorskip("distributed", reason="dask[distributed] is not installed (extra 'cluster')")

from mcgru.data import build_dataset, cases  # noqa: E402
from mcgru.data.cache.layout import CONTENT_DIGEST_ATTR  # noqa: E402
from mcgru.simulate import _dask, column  # noqa: E402
from mcgru.units import G  # noqa: E402

DT = 0.02


@pytest.fixture(scope="module")
def cluster():
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None, host="127.0.0.1") as local, \
            distributed.Client(local) as client:
        yield local, client


def _analyses_started(client) -> int:
    return len(client.get_events(_dask.STARTED_TOPIC))


def _pulse(n_steps: int, pga_g: float) -> np.ndarray:
    t = np.arange(n_steps) * DT
    return np.where(t < 0.6, np.sin(2 * np.pi * t / 0.6), 0.0) * pga_g * G


def test_a_dask_build_is_the_local_pools_bit_for_bit_and_an_interrupted_one_resumes(cluster, tmp_path):
    local_cluster, client = cluster
    local = build_dataset("column", "smoke", data_dir=tmp_path / "local", progress=False)

    def stop_after_two(saved, total):
        if saved >= 2:  # smoke: one analysis per part
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        build_dataset("column", "smoke", data_dir=tmp_path / "dask", progress=False,
                      on_chunk=stop_after_two, scheduler=local_cluster.scheduler_address)
    assert not list((tmp_path / "dask").glob("*.h5"))
    saved = len(list((tmp_path / "dask").glob("*.parts/part-*.npz")))
    assert saved >= 2
    before = _analyses_started(client)
    remote = build_dataset("column", "smoke", data_dir=tmp_path / "dask", progress=False,
                           scheduler=local_cluster.scheduler_address)
    assert _analyses_started(client) - before == 4 - saved  # only the missing ones ran
    assert remote.name == local.name
    with h5py.File(local) as a, h5py.File(remote) as b:
        assert a.attrs[CONTENT_DIGEST_ATTR] == b.attrs[CONTENT_DIGEST_ATTR]
        for split in cases.SPLITS:
            for name in ("cells", "responses", "status", "reason"):
                np.testing.assert_array_equal(a[split][name][...], b[split][name][...])


def test_statuses_and_time_limits_are_the_local_pools(cluster):
    _, client = cluster
    records = np.stack([_pulse(50, 0.3), _pulse(50, 0.3)])
    failed = dict((i, (s, r)) for i, _, s, r in column.simulate_iter(
        records, DT, 1.6, 0.38, tolerance=1e-300, scheduler=client))
    assert sorted(failed) == [0, 1]
    assert all(s == "failed" and "retry ladder" in r for s, r in failed.values())
    [(_, x, status, reason)] = column.simulate_iter(records[:1], DT, 1.6, 0.38, time_limit_s=0.0,
                                                    scheduler=client)
    assert status == "timeout" and "wall-clock" in reason and np.isnan(x).all()
    ok = {i: x for i, x, s, _ in column.simulate_iter(records, DT, [1.6, 2.1], [0.38, 0.1],
                                                      scheduler=client) if s == "ok"}
    local = column.simulate(records, DT, [1.6, 2.1], [0.38, 0.1], workers=2, progress=False)
    # OpenSees' float64 result depends on what the process analysed before, in the last bits
    # (~1e-13 relative; the local pool with 1 or 2 workers differs as much): compared to 1e-11
    np.testing.assert_allclose(np.stack([ok[0], ok[1]]), local.displacement, rtol=1e-11, atol=1e-15)


def test_a_worker_killed_mid_analysis_costs_a_rerun_only(cluster):
    """SIGKILL the worker process that runs an analysis: Dask runs it again on a worker, every
    row comes back once, ok."""
    _, client = cluster
    records = np.stack([_pulse(1500, 0.05 * (1 + k)) for k in range(4)])
    before = _analyses_started(client)
    iterator = column.simulate_iter(records, DT, 1.6, 0.38, scheduler=client)
    index, _, status, reason = next(iterator)
    results = {index: (status, reason)}
    running = [m for _, m in client.get_events(_dask.STARTED_TOPIC)[before:] if m["index"] != index]
    assert running  # the other worker has started the next analysis
    address = running[-1]["worker"]
    os.kill(client.run(os.getpid, workers=[address])[address], signal.SIGKILL)
    for index, _, status, reason in iterator:
        results[index] = (status, reason)
    assert sorted(results) == [0, 1, 2, 3]
    assert all(status == "ok" for status, _ in results.values()), results
