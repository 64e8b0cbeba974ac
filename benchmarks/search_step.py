"""What one candidate of InterSAD-T's probe search costs with the sensitivity proxy's scikit-learn
iForest and with its vectorised stand-in (``proxy.surrogates``), whether the two rank probes
alike, and how long one seed's default search takes.

    python benchmarks/search_step.py --body cheetah
    python benchmarks/search_step.py --body ant --sequences 60
    python benchmarks/search_step.py --body walker --no-search proxy.num_normal=200   # recipe overrides too

Both proxies are the recipe's (``components.registry.make_proxy`` with the body preset's config and
the given overrides; training seed 0): the same fleet, perturbations, initial states and noise,
only the detector fitted on it differs. Each of ``--sequences`` shared random sequences
(``SharedRandomSequence(T, action_dim, seed=2000 + k)``) is scored by both, one after the other, in
this process: ``candidate_s`` is the median time of a candidate, ``speedup`` their ratio (measured
in one run, so a busy machine slows both), ``rank_correlation`` the Spearman correlation of their
scores over the sequences, and ``regret`` how much lower the scikit-learn score of the fast
proxy's best sequence is than the best scikit-learn score. ``rank_correlation_reseeded``: the
same correlation between the scikit-learn proxy and itself with its forests seeded otherwise,
about the most any stand-in can reach (a forest of 100 trees on 500 rows is noisy). ``search_s``:
the wall time of seed 0's search with the recipe's schedule, validators and ``workers`` (default:
one per CPU), scored with the surrogate as the recipe does. The last line is JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch
from hydra import compose, initialize_config_dir
from scipy.stats import spearmanr

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from components import registry  # noqa: E402
from intersad.detectors import seeded  # noqa: E402
from intersad.probe_search import SearchSchedule, search_probe  # noqa: E402
from intersad.probes import SharedRandomSequence  # noqa: E402
from intersad.workers import ScorePool  # noqa: E402

CONFIG = Path(__file__).resolve().parents[1] / "recipes" / "config" / "intersad_t"


def timed(objective, probe) -> tuple[float, float]:
    start = time.perf_counter()
    score = float(objective(probe))
    return score, time.perf_counter() - start


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--body", default="cheetah", help=f"a shipped body ({', '.join(registry.BODIES)})")
    parser.add_argument("--sequences", type=int, default=40, help="random sequences both proxies score")
    parser.add_argument("--no-search", action="store_true", help="skip timing the default search")
    parser.add_argument("overrides", nargs="*", help="recipe config overrides (key=value), e.g. workers=1")
    args = parser.parse_args(argv)
    if args.sequences < 3:
        parser.error(f"--sequences {args.sequences}: a rank correlation needs at least 3")
    with initialize_config_dir(config_dir=str(CONFIG), version_base=None):
        cfg = compose("config", overrides=[f"body={args.body}", *args.overrides])
    torch.set_num_threads(cfg.torch_threads)  # as the recipe
    load = os.getloadavg()[0]
    slow, fast = registry.make_proxy(cfg, 0, surrogates=False), registry.make_proxy(cfg, 0)
    horizon, action_dim = cfg.env.horizon, slow.fleet.action_spec.shape[-1]
    print(f"{args.body}: {args.sequences} random sequences, proxy of {slow.fleet.num_systems} systems in "
          f"{len(slow.groups)} groups; fitted: {type(slow.fitted['iforest']).__name__} and "
          f"{type(fast.fitted['iforest']).__name__} (load {load:.2f} before)")
    reseeded = registry.make_proxy(cfg, 0, surrogates=False)
    reseeded.fitted = {name: seeded(d, reseeded.seed + 1) for name, d in reseeded.fitted.items()}
    scores, times = {"sklearn": [], "fast": [], "reseeded": []}, {"sklearn": [], "fast": []}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # an unstable system is scored from its frozen state
        for k in range(args.sequences):
            probe = SharedRandomSequence(horizon, action_dim, seed=2000 + k)
            pair = [("sklearn", slow), ("fast", fast)]
            for name, proxy in pair if k % 2 == 0 else pair[::-1]:  # neither always first
                score, seconds = timed(proxy, probe)
                scores[name].append(score)
                times[name].append(seconds)
            scores["reseeded"].append(float(reseeded(probe)))
            print(f"sequence {k:3d}  sklearn {scores['sklearn'][-1]:.4f} ({times['sklearn'][-1]:.3f} s)  "
                  f"fast {scores['fast'][-1]:.4f} ({times['fast'][-1]:.3f} s)")
    candidate = {name: float(np.median(t)) for name, t in times.items()}
    rho = float(spearmanr(scores["sklearn"], scores["fast"])[0])
    ceiling = float(spearmanr(scores["sklearn"], scores["reseeded"])[0])
    regret = float(max(scores["sklearn"]) - scores["sklearn"][int(np.argmax(scores["fast"]))])
    out = {"body": args.body, "candidate_s": {k: round(v, 4) for k, v in candidate.items()},
           "speedup": round(candidate["sklearn"] / candidate["fast"], 2), "rank_correlation": round(rho, 4),
           "rank_correlation_reseeded": round(ceiling, 4), "regret": round(regret, 4), "sequences": args.sequences,
           "load_before": round(load, 2)}
    print(f"candidate: sklearn {candidate['sklearn']:.3f} s, fast {candidate['fast']:.3f} s ({out['speedup']}x); "
          f"Spearman {rho:.3f} (scikit-learn reseeded: {ceiling:.3f}); regret {regret:.4f}")

    if not args.no_search:
        validators = registry.make_validators(cfg, 0)
        schedule = SearchSchedule(**cfg.search)
        start = time.perf_counter()
        with ScorePool(cfg.workers, address=cfg.ray.address) as pool:
            result = search_probe(fast, horizon, action_dim, schedule=schedule, validators=validators, seed=0,
                                  pool=pool)
            out["workers"] = pool.workers
        out["search_s"] = round(time.perf_counter() - start, 1)
        out["search_score"] = round(result.score, 4)
        print(f"one seed's search: {out['search_s']} s on {out['workers']} workers (score {result.score:.4f})")
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
