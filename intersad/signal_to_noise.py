"""``SignalToNoise``: how revealing a probe is of a miscalibrated sensor, label-free, over a normal
fleet (InterSAD-R's search objective on robot fleets). It reads no test fleet and no label.
"""

from __future__ import annotations

import numpy as np

from intersad.evaluation import probe
from intersad.features import features


class SignalToNoise:
    """How revealing a probe is of a miscalibrated sensor, label-free: over a fleet of
    normal systems, each step's squared typical response over its squared spread, averaged over
    the steps.

    A sensor that reports ``scale x`` the truth moves every system's response by ``(scale - 1)``
    times its typical value, a biased one by its bias: either stands out where the response is
    large and the normal systems agree on it. This is SEN's relative form
    (``intersad.losses.SENLoss``, ``var / mean^2``) turned over: its average would be ruled by the
    steps no probe moves (a robot at rest in its first steps reports ~0 reward), this one by the
    steps where the probe reveals most. Both statistics are robust, because a search exploits
    whatever they miss:

    - typical response: the median. A step that most systems report as 0 counts for nothing,
      however much a few others report (their mean would credit it);
    - spread: the larger of the interquartile range's and the central 99%'s Gaussian-equivalent
      standard deviation (both equal the std of a normal distribution). Detectors are misled by
      normal systems in the tails, so a probe that puts some there pays for it.

    Args:
        fleet: normal systems only (a training fleet); one probe runs over its slots (all of them,
            by default).
        feature: the response kind (``intersad.features``; InterSAD-R: ``"reward"``).
            ``"reward_deviation"`` is read as ``"reward"``: a deviation's median is 0 by construction,
            and a scale or a bias moves the reward itself.
        seed: the fleet's initial states and noise, the same for every probe scored.
    """

    def __init__(self, fleet, *, feature: str = "reward", seed: int = 0):
        if fleet.batch_size[0] < 2:
            raise ValueError(f"SignalToNoise needs a fleet probing at least 2 systems, got {fleet.batch_size[0]}")
        self.fleet, self.seed = fleet, seed
        self.feature = "reward" if feature == "reward_deviation" else feature

    def __call__(self, policy) -> float:
        self.fleet.set_seed(self.seed)
        x = np.asarray(features(probe(self.fleet, policy), kind=self.feature), dtype=np.float64)
        low, q1, median, q3, high = np.quantile(x, [0.005, 0.25, 0.5, 0.75, 0.995], axis=0)
        spread = np.maximum((q3 - q1) / 1.349, (high - low) / 5.152)
        tiny = 1e-12 * max(float(np.abs(x).max()), 1.0) ** 2  # a step all report alike: large, finite
        return float(np.mean(median ** 2 / (spread ** 2 + tiny)))
