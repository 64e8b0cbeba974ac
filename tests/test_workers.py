"""Scoring side by side: a pool of worker processes or Ray tasks returns what a serial loop returns."""

import pytest
import torch

from components.bodies import CHEETAH
from components.detectors import BatchIForest, IForest
from intersad.probe_search import SearchSchedule, search_probe
from intersad.probes import OpenLoopSequence
from intersad.sensitivity import SensitivityProxy
from intersad.workers import ScorePool

BATCH = [torch.rand(10, 6, generator=torch.Generator().manual_seed(k)) * 2 - 1 for k in range(5)]


def small_proxy(seed=3):
    return SensitivityProxy(CHEETAH, num_normal=60, per_group=10, draws=1, obs_noise=0.02, seed=seed,
                            detectors={"iforest": IForest()}, surrogates={"iforest": BatchIForest()})


@pytest.mark.slow
def test_a_pool_of_processes_scores_every_candidate_as_this_process_does_in_order():
    proxy = small_proxy()
    serial = [proxy(OpenLoopSequence(a)) for a in BATCH]
    assert len(set(serial)) == len(serial)  # distinct scores: an order mixed up would show
    with ScorePool(2) as pool:
        assert pool.parallel and pool.score(proxy, BATCH) == serial
        assert pool.score(proxy, BATCH[::-1]) == serial[::-1]  # the objective sent once, reused by each worker
        other = small_proxy(seed=4)  # a second objective is told apart from the first
        assert pool.score(other, BATCH[:2]) == [other(OpenLoopSequence(a)) for a in BATCH[:2]]


@pytest.mark.slow
def test_a_local_ray_instance_scores_every_candidate_as_this_process_does():
    pytest.importorskip("ray")
    proxy = small_proxy()
    with ScorePool(2, address="local") as pool:
        assert pool.score(proxy, BATCH) == [proxy(OpenLoopSequence(a)) for a in BATCH]
    import ray

    assert not ray.is_initialized()  # the instance it started is shut down with it


@pytest.mark.slow
def test_a_search_scored_by_workers_is_the_serial_search():
    proxy, validator = small_proxy(), small_proxy(seed=1_000_003)
    schedule = SearchSchedule(initial=4, generations=2, population=3, elites=2, finalists=2)
    serial = search_probe(proxy, 10, 6, schedule=schedule, validators=[validator], seed=5, progress=False)
    with ScorePool(2) as pool:
        parallel = search_probe(proxy, 10, 6, schedule=schedule, validators=[validator], seed=5, progress=False,
                                pool=pool)
    assert torch.equal(serial.probe.actions, parallel.probe.actions) and serial.score == parallel.score
    assert serial.history == parallel.history and serial.rs_selected_score == parallel.rs_selected_score


def test_an_objective_that_cannot_travel_or_a_bad_worker_count_is_refused_naming_the_way_out():
    class Unpicklable:
        def __reduce__(self):
            raise TypeError("holds a live simulator")

        def __call__(self, probe):
            return 0.0

    with ScorePool(2) as pool, pytest.raises(TypeError, match=r"\(workers=1\)"):
        pool.score(Unpicklable(), BATCH[:1])
    assert ScorePool(1).score(Unpicklable(), BATCH[:1]) == [0.0]  # in this process it needs no pickling
    closed = ScorePool(1)
    closed.close()  # as a run stopping its searches on Ctrl-C: a search still running ends at its next score
    with pytest.raises(RuntimeError, match="closed"):
        closed.score(Unpicklable(), BATCH[:1])
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="workers"):
            ScorePool(bad)
