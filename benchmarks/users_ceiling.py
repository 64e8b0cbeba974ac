"""What any probe can reach on the synthetic users: oracle probes that know each user's taste.

    python benchmarks/users_ceiling.py                     # 2 test fleets of 10,000 users, ratios .005/.01/.015
    python benchmarks/users_ceiling.py --systems 2000 --fleets 1

A fake-clicker (``intersad.reward_anomalies.FakeClicks``) changes the clicks of k = 1, 2, 3 of its
10 pages by one (ratio .005, .01, .015), up or down. Whether a changed page shows depends on where
the page puts the user: on a page nobody clicks (interest far below the first item's threshold) a
click up shows without fail and a click down is impossible; on a page held mid-band (interest half
a ``click_step`` from either threshold) both show, but the page's logistic noise moves a normal
user by one click too (about 1.3% of such pages at ``click_noise`` .05). These oracle probes read
each user's current taste (``SyntheticUsersEnv.taste``, hidden from a real probe) and put every
page where they mean to, exactly: an upper bound for a probe that reads only the state. Each is
scored by how far a user's clicks stray from where its probe put them: any click on a no-click page
(weighted 100), plus the clicks' distance from their median over the held pages.

Probes: ``no clicks`` (every page), ``band 1`` / ``band 2`` (every page held mid-band at one or two
clicks), ``half and half`` (no-click and band-1 pages in turn). Prints a markdown table (ROC-AUC,
AP, precision@n: the mean over the fleets) and a last JSON line. Labels are read here to measure.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from components.users import make_users  # noqa: E402
from components.users.synthetic import SyntheticUsersEnv  # noqa: E402
from intersad import keys  # noqa: E402
from intersad.evaluation import probe  # noqa: E402
from intersad.features import features  # noqa: E402
from intersad.metrics import detection_metrics  # noqa: E402

HORIZON = 10
NO_CLICK = None
BAND_1, BAND_2 = 0.9, 1.4  # mid-band interest at the default click_threshold .65 and click_step .5
PROBES = {"no clicks": [NO_CLICK] * HORIZON, "band 1": [BAND_1] * HORIZON, "band 2": [BAND_2] * HORIZON,
          "half and half": [NO_CLICK, BAND_1] * (HORIZON // 2)}


def oracle(env: SyntheticUsersEnv, interest: list):
    """A policy holding each user's interest on page t at ``interest[t]`` (``NO_CLICK``: a blank page),
    reading its current taste."""
    def policy(td):
        target = interest[int(td.get(keys.STEP_COUNT)[0])]  # every slot is on the same page
        taste = env.taste
        if target is NO_CLICK:
            return td.set(keys.ACTION, torch.zeros_like(taste))
        # a = lam * sign(w): interest lam * |w|_1 / sqrt(27); lam <= 1 keeps a in [-1, 1]
        lam = (target * math.sqrt(taste.shape[-1]) / taste.abs().sum(-1, keepdim=True)).clamp(max=1.0)
        return td.set(keys.ACTION, lam * taste.sign())
    return policy


def stray(clicks: np.ndarray, interest: list) -> np.ndarray:
    blank = np.array([t is NO_CLICK for t in interest])
    score = 100.0 * clicks[:, blank].sum(1)
    if (~blank).any():
        held = clicks[:, ~blank]
        score += np.abs(held - np.median(held, axis=1, keepdims=True)).sum(1)
    return score


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--systems", type=int, default=10_000)
    parser.add_argument("--fleets", type=int, default=2, help="test fleets per ratio (seeds 1000, 1001, ...)")
    parser.add_argument("--ratios", type=float, nargs="+", default=[0.005, 0.01, 0.015])
    args = parser.parse_args(argv)
    if args.systems < 200:
        parser.error(f"--systems={args.systems}: needs >= 200 (1% fake-clickers, at least 2)")
    if args.fleets < 1:
        parser.error(f"--fleets={args.fleets}: needs >= 1")
    rows = []
    for ratio in args.ratios:
        for name, interest in PROBES.items():
            per_fleet = []
            for seed in range(1000, 1000 + args.fleets):
                env = make_users(SyntheticUsersEnv, args.systems, 0.01, ratio, horizon=HORIZON, seed=seed)
                score = stray(features(probe(env, oracle(env, interest)), "reward"), interest)
                # integer scores tie a lot: a tie broken at random, as no detector can do better among equals
                score = score + 1e-6 * np.random.default_rng(seed).random(score.shape)
                per_fleet.append(detection_metrics(env.labels.numpy(), score))
            rows.append({"ratio": ratio, "probe": name,
                         **{k: float(np.mean([m[k] for m in per_fleet])) for k in per_fleet[0]}})
    print("| fake-click ratio | oracle probe | ROC-AUC | AP | precision@n |\n|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['ratio']} | {r['probe']} | {r['roc_auc']:.3f} | {r['ap']:.3f} | {r['precision_at_n']:.3f} |")
    result = {"systems": args.systems, "fleets": args.fleets, "rows": rows}
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
