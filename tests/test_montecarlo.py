"""Runs by the hundred: a Monte Carlo of dynamic runs through one call, the same bits in this
process, in local worker processes and on a Dask cluster."""

from __future__ import annotations

import numpy as np
import pytest

from toolkit.experiments.montecarlo import TIMING_FIELDS, Variant, run_montecarlo
from toolkit.experiments.uncertainty import uncertainty_variants


def _sample(seed: int) -> list[Variant]:
    return [s.variant for s in uncertainty_variants(3, 0.1, seed=seed, duration=0.05)]


@pytest.fixture(scope="module")
def variants():
    return _sample(4)


def test_sampled_variants_are_seeded_and_differ(variants):
    again = _sample(4)
    assert again == variants
    scales = [v.changes["dynamics"]["disturbances"]["mass_scale"] for v in variants]
    assert len(set(scales)) == 3 and all(0.9 <= s <= 1.1 for s in scales)
    seeds = {v.changes["dynamics"]["disturbances"]["noise_seed"] for v in variants}
    assert len(seeds) == 3
    assert _sample(5) != variants


@pytest.fixture(scope="module")
def serial(variants):
    return run_montecarlo(variants, ["vprnn"], jobs=1)


def test_one_call_runs_every_variant_and_keeps_timing_apart(serial, variants):
    assert [r.variant for r in serial.rows] == [v.key for v in variants]
    assert all(r.status == "ok" for r in serial.rows), [r.error for r in serial.rows]
    for r in serial.rows:
        assert not set(TIMING_FIELDS) & set(r.result)
        assert r.timing["real_time_factor"] > 0
        assert r.result["regime"] == "dynamic" and r.result["ticks"] == 50
    # the samples change the outcome (different stiffness, masses, noise)
    f = serial.column("incision_force_max")
    assert len(f) == 3 and len(set(f.tolist())) == 3


def test_a_failing_variant_is_a_row_with_its_error(variants):
    bad = Variant("bad", "paper_sinusoid_dynamic", {"duration": 0.01, "dynamics": {"physics_dt": 3e-4}})
    res = run_montecarlo([variants[0], bad], ["vprnn"], jobs=1)
    assert res.rows[0].status == "ok" and res.rows[1].status == "error"
    assert "physics_dt" in res.rows[1].error


@pytest.mark.slow
def test_local_processes_give_the_same_bits(serial, variants):
    par = run_montecarlo(variants, ["vprnn"], jobs=2)
    assert par.results() == serial.results()


@pytest.mark.slow
def test_a_dask_cluster_gives_the_same_bits(serial, variants):
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        res = run_montecarlo(variants, ["vprnn"], scheduler=cluster.scheduler_address)
    assert res.where.startswith("dask")
    assert res.results() == serial.results()
    assert np.all(serial.column("tau_abs_max_nm") > 0)
