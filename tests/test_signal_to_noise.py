"""InterSAD-R's search objective on robot fleets: the signal-to-noise of the reward over normal systems."""

import numpy as np
import pytest

from components import registry
from intersad.evaluation import probe
from intersad.features import features
from intersad.metrics import roc_auc
from intersad.probe_search import SearchSchedule, search_probe
from intersad.probes import SharedRandomSequence
from intersad.signal_to_noise import SignalToNoise

ROBOTS = dict(name="cheetah_reward", kind="fleet", body="cheetah", reward_anomaly="scale", obs_noise=0.02, horizon=10)


def robots(num, anomaly_ratio=0.0, scale=1.5, seed=0):
    return registry.make_systems(ROBOTS, num_systems=num, anomaly_ratio=anomaly_ratio, strength=scale, seed=seed)


def test_the_score_repeats_and_tells_probes_apart():
    snr = SignalToNoise(robots(60), seed=3)
    first, second = SharedRandomSequence(10, 6, seed=0), SharedRandomSequence(10, 6, seed=5)
    assert snr(first) == snr(first)  # re-seeded: the same initial states and noise every call
    assert snr(first) > 10 * snr(second)  # measured 2.6 against 0.03


def test_the_score_is_the_median_over_a_robust_spread_per_step():
    fleet, seq = robots(80), SharedRandomSequence(10, 6, seed=1)
    fleet.set_seed(5)
    x = np.asarray(features(probe(fleet, seq), kind="reward"), dtype=np.float64)
    low, q1, median, q3, high = np.quantile(x, [0.005, 0.25, 0.5, 0.75, 0.995], axis=0)
    spread = np.maximum((q3 - q1) / 1.349, (high - low) / 5.152)
    expected = np.mean(median ** 2 / (spread ** 2 + 1e-12))
    assert SignalToNoise(fleet, seed=5)(seq) == pytest.approx(expected, rel=1e-6)
    # a deviation from each system's median reads the reward itself (the deviations' median is 0)
    assert SignalToNoise(fleet, feature="reward_deviation", seed=5)(seq) == pytest.approx(expected, rel=1e-6)


@pytest.mark.slow
def test_searching_it_finds_a_probe_that_reveals_a_mis_scaled_sensor_better_than_random_ones():
    # label-free: the search sees 150 normal robots; the test fleet (another seed) has 10% scaled by 1.2
    snr = SignalToNoise(robots(150, seed=2), seed=2)
    found = search_probe(snr, 10, 6, schedule=SearchSchedule(initial=8, generations=4, population=8, elites=2,
                                                              finalists=0), seed=0, progress=False)
    test = robots(400, anomaly_ratio=0.1, scale=1.2, seed=50)
    detector = registry.named_detectors(["ocsvm"])["ocsvm"]

    def auc(policy):
        test.set_seed(7)
        td = probe(test, policy)
        x = features(td, "reward")
        return roc_auc(td["system", "label"][:, 0].numpy(), detector.fit(x).decision_scores_)

    random = [auc(SharedRandomSequence(10, 6, seed=s)) for s in range(8)]
    assert found.score > found.rs_selected_score
    assert auc(found.probe) > max(np.median(random) + 0.1, 0.85), (auc(found.probe), random)


def test_a_fleet_of_one_is_refused():
    with pytest.raises(ValueError, match="at least 2 systems"):
        SignalToNoise(registry.make_systems(ROBOTS, num_systems=1, anomaly_ratio=0.0, strength=1.5, seed=0))
