"""Score a new labelled fleet like the checkpoint's test fleets, without retraining.

    python recipes/score.py runs/intersad_t/cheetah-.../checkpoints/intersad_t/seed0/checkpoint.pt
    python recipes/score.py CKPT --systems 500 --anomaly-ratio 0.05 --seed 7 --detector lof
    python recipes/score.py CKPT --set env.weights_dir=/data/virtualtaobao   # any stored setting

Builds a fleet of the kind the checkpoint was tested on (its stored config: bodies with their
defect, users who fake clicks or bodies with a miscalibrated reward sensor, at the run's first
anomaly strength: ``components.registry.make_systems``), screens it (``intersad.screening.screen`` writes
scores.csv and ranking.png into ``--out``, default scores/ beside the checkpoint) and prints
ROC-AUC / AP against the fleet's hidden labels plus the ten most anomalous systems. To screen a
fleet of your own, use ``intersad screen``.
A relative path in the stored config (``env.weights_dir``) is read from the directory the run
was started in. A bad checkpoint or option prints one line (``error: ...``) and exits with status 2.
"""

import argparse
import functools
import importlib.util
from pathlib import Path

from omegaconf import OmegaConf

from components import registry
from components.cli import checkpoint_method, detector_option
from intersad.checkpoint import load_checkpoint
from intersad.config import ArgumentParser, ConfigError, fleet_too_big, one_line_errors
from intersad.features import FEATURE_KINDS
from intersad.screening import screen


def started_in(checkpoint: Path, run_dir: str) -> Path | None:
    """The directory the run was started in: its run directory less the relative ``run_dir`` it was given."""
    run = next((p.parent for p in checkpoint.resolve().parents if p.name == "checkpoints"), None)
    rel = Path(run_dir)
    if run is None or rel.is_absolute() or run.parts[-len(rel.parts):] != rel.parts:
        return None
    return run.parents[len(rel.parts) - 1]


def resolve_paths(config: dict, base: Path | None) -> dict:
    """``env.weights_dir`` made absolute against ``base`` (the directory the run started in)."""
    weights = config["env"].get("weights_dir")
    if base is not None and weights and not Path(weights).is_absolute():
        config["env"]["weights_dir"] = str(base / weights)
    return config


def _setting(config: dict, item: str):
    """``--set KEY=VALUE`` as a config to merge, checked by the rule of KEY in the recipe that wrote ``config``."""
    key, sep, _ = item.partition("=")
    try:
        setting = OmegaConf.from_dotlist([item])
    except Exception as e:  # a malformed KEY=VALUE
        raise ConfigError(f"--set {item}: {' '.join(str(e).split())}") from e
    rules = _rules("intersad_t" if "body" in config else "intersad_r")  # InterSAD-T's configs have a body section
    node = config
    for part in key.split("."):
        if not sep or not isinstance(node, dict) or part not in node:
            if sep and key in rules:  # a setting newer than the checkpoint (e.g. test.gains): its rule checks it
                break
            raise ConfigError(f"--set {item}: no key {key} in the checkpoint's config (--set KEY=VALUE)")
        node = node[part]
    owner = max((k for k in rules if key == k or key.startswith(k + ".")), key=len, default=None)
    if owner is not None:  # the value its rule reads, e.g. the whole policy for --set policy.name=...
        value = OmegaConf.select(OmegaConf.merge(config, setting), owner)
        problem = rules[owner](OmegaConf.to_container(value) if OmegaConf.is_config(value) else value)
        if problem:
            raise ConfigError(f"--set {item}: {problem}")
    return setting


@functools.cache
def _rules(recipe: str) -> dict:
    spec = importlib.util.spec_from_file_location(f"_{recipe}_rules", Path(__file__).with_name(f"{recipe}.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.RULES


@one_line_errors
def main(argv=None) -> dict:
    parser = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint")
    parser.add_argument("--systems", type=int, default=1000)
    parser.add_argument("--anomaly-ratio", type=float, default=None, help="default: the run's test ratio")
    parser.add_argument("--seed", type=int, default=12345)
    parser.add_argument("--detector", default=None,
                        help="default: the one the checkpoint chose, else the run's test detector")
    parser.add_argument("--feature", default=None, help="default: the run's test feature")
    parser.add_argument("--out", default=None, help="where scores.csv and ranking.png go (default: scores/ beside "
                        "the checkpoint)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a stored setting, e.g. env.weights_dir=DIR, or set one of the recipe's "
                        "newer than the checkpoint, e.g. test.gains=[0.4,0.5,1.0] (repeatable)")
    args = parser.parse_args(argv)
    if args.anomaly_ratio is not None and not 0 < args.anomaly_ratio < 1:
        parser.error(f"--anomaly-ratio={args.anomaly_ratio}: must be in (0, 1) (ROC-AUC needs both classes)")
    if args.systems < 2:
        parser.error(f"--systems={args.systems}: must be >= 2")
    if args.feature is not None and args.feature not in FEATURE_KINDS:
        parser.error(f"--feature={args.feature}: must be one of {list(FEATURE_KINDS)}")
    detector = detector_option(args.detector)
    if args.out is not None and Path(args.out).exists() and not Path(args.out).is_dir():
        parser.error(f"--out={args.out}: a file, not a directory (scores.csv and ranking.png go in it)")

    state = load_checkpoint(args.checkpoint)
    config = resolve_paths(state["config"], started_in(Path(args.checkpoint), state["config"].get("run_dir", "")))
    config = OmegaConf.to_container(OmegaConf.merge(config, *(_setting(config, item) for item in args.set)))
    ratio = config["test"]["anomaly_ratio"] if args.anomaly_ratio is None else args.anomaly_ratio
    problem = fleet_too_big(args.systems, config["env"]["horizon"], registry.system_sizes(config["env"]))
    if problem:
        parser.error(f"--systems={args.systems}: {problem}")
    if args.feature:
        config["test"]["feature"] = args.feature
    method = checkpoint_method({**state, "config": config}, detector)
    if method.feature == "embedding" and method.encoder is None:
        parser.error(f"--feature={method.feature}: this checkpoint's probe has no encoder (a searched probe); "
                     f"use response, state, trajectory, reward or reward_deviation")
    try:
        fleet = registry.make_systems(config["env"], num_systems=args.systems, anomaly_ratio=ratio, seed=args.seed,
                                      strength=config.get("anomaly", {}).get("strengths", [None])[0])
    except FileNotFoundError as e:  # a model file of the user simulator
        raise ConfigError(f"env.weights_dir={config['env'].get('weights_dir')}: {e}") from e
    out = Path(args.checkpoint).parent / "scores" if args.out is None else Path(args.out)
    found = screen(fleet, method, out,
                   labels=fleet.labels.numpy(), seed=args.seed)
    print(f"{state['body']}: {args.systems} systems, checkpoint at iteration {state['iteration']}; wrote {out}/")
    if found["metrics"] is None:
        print(f"no metrics: the fleet's {int(fleet.labels.sum())} anomalous systems leave one class only")
    else:
        print(" ".join(f"{k}={v:.3f}" for k, v in found["metrics"].items()))
    print("most anomalous systems:", [int(name) for name, _, _ in found["top"]])
    if found["unstable"].any():
        print(f"unstable while probed (ranked first): {int(found['unstable'].sum())} systems")
    return found["metrics"]


if __name__ == "__main__":
    main()
