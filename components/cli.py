"""The ``intersad`` command (``pip install -e .`` puts it on the PATH).

    intersad screen CHECKPOINT FLEET [--out DIR] [--top 10] [--detector NAME] [--seed 0]

Probes every system of FLEET once with the checkpoint's probe, scores them with its detector
(fitted on FLEET), and writes ``DIR/scores.csv`` (system, score, rank, unstable[, label]) and
``DIR/ranking.png``; prints the top ranks, and ROC-AUC / AP when FLEET has labels. FLEET is

- a directory of MJCF files, one system each (its file name is its name), and optionally a
  ``labels.csv`` (``system,label`` rows, label 1 = known anomalous); every file must compile to the
  sizes of the body the checkpoint was trained on (parameters may differ, elements may not);
- or a YAML fleet: a body (default: the checkpoint's) and its systems, each the nominal body, a
  shipped defect's name or a list of edits (as ``env.defect``), optionally repeated and labelled::

      body: path/to/robot.xml
      systems:
        - {name: nominal, repeat: 90}
        - {name: worn, repeat: 10, label: 1, defect: [{kind: actuator, field: gear, names: [hip], scale: 0.8}]}

The probe runs under the checkpoint run's settings (horizon, observation noise, reset, mass,
control step). A bad argument prints one line (``error: ...``) and exits with status 2.
"""

from __future__ import annotations

import argparse
import csv
import os
from pathlib import Path

from omegaconf import OmegaConf

from components import registry
from intersad.checkpoint import load_checkpoint
from intersad.config import ConfigError, one_line_errors
from intersad.evaluation import Method
from intersad.fleet import FleetEnv
from intersad.screening import screen

PROBE_SETTINGS = ("horizon", "obs_noise", "reset", "mass", "control_timestep", "backend")


def checkpoint_method(state: dict, detector=None) -> Method:
    """The method a checkpoint holds: its policy, encoder (a trained loop's) and detector, which is
    ``detector`` if given, else the one its probe search chose, else its run's ``test.detector``."""
    config, modules = state["config"], state["modules"]
    chosen = state["extra"].get("detector")
    if detector is None and chosen is not None:  # a search's choice among its run's proxy.detectors
        detector = next((d for d in config.get("proxy", {}).get("detectors", []) if registry.key(d) == chosen), chosen)
    detector = config["test"]["detector"] if detector is None else detector
    encoder = getattr(modules.get("model_loss"), "encoder", None)  # a searched probe has no encoder
    return Method("checkpoint", modules["policy"], registry.build("detector", detector), config["test"]["feature"],
                  encoder=encoder)


def _labels_csv(path: Path, names: list[str]) -> list[bool] | None:
    if not path.is_file():
        return None
    with open(path) as f:
        rows = {r["system"]: r["label"] for r in csv.DictReader(f)}
    missing = [n for n in names if n not in rows]
    if missing:
        raise ConfigError(f"{path}: no label for systems {missing[:5]} (rows: system,label)")
    return [rows[n].strip() in ("1", "true", "True") for n in names]


def load_fleet(path: str | os.PathLike, env: dict, seed: int = 0) -> tuple[FleetEnv, list[str], list[bool] | None]:
    """The fleet ``path`` describes (a directory of MJCF files or a YAML file), probed under ``env``'s
    settings: ``(fleet, names, labels or None)``."""
    path = Path(path)
    settings = {k: env[k] for k in PROBE_SETTINGS if k in env}
    if path.is_dir():
        files = sorted(path.glob("*.xml"))
        if len(files) < 2:
            raise ConfigError(f"{path}: {len(files)} MJCF files (*.xml); a fleet to screen needs >= 2")
        trained = env["body"]  # a name, a path, or {path, sensors, reward_sensor}: each file read alike
        options = {k: v for k, v in trained.items() if k != "path"} if isinstance(trained, dict) else {}
        body = registry.body(trained)
        systems = [registry.body({**options, "path": str(f)}) for f in files]
        names = [f.stem for f in files]
        labels = _labels_csv(path / "labels.csv", names)
    elif path.is_file():
        spec = OmegaConf.to_container(OmegaConf.load(path), resolve=True)
        if not isinstance(spec, dict) or not isinstance(spec.get("systems"), list):
            raise ConfigError(f"{path}: a YAML fleet is a mapping with a list 'systems' (and optionally 'body')")
        body_value = spec.get("body", env["body"])
        if isinstance(body_value, str) and not os.path.isabs(body_value) and body_value not in registry.BODIES:
            body_value = str(path.parent / body_value)  # a file named relative to the fleet file
        body = registry.body(body_value)
        systems, names, given = [], [], []
        for i, entry in enumerate(spec["systems"]):
            entry = entry or {}
            unknown = set(entry) - {"name", "repeat", "label", "defect"}
            if unknown:
                raise ConfigError(f"{path}: systems entry {i} has unknown keys {sorted(unknown)} "
                                  f"(name, repeat, label, defect)")
            defect = registry.defect(entry["defect"], body.name) if entry.get("defect") is not None else None
            repeat = int(entry.get("repeat", 1))
            name = str(entry.get("name", f"system{i}"))
            for r in range(repeat):
                systems.append(defect)
                names.append(name if repeat == 1 else f"{name}_{r}")
                given.append(entry.get("label"))
        if any(g is None for g in given) and not all(g is None for g in given):
            raise ConfigError(f"{path}: some systems have a label and some do not; label all or none")
        labels = None if given[0] is None else [bool(g) for g in given]
    else:
        raise ConfigError(f"{path}: no such fleet (a directory of MJCF files or a YAML file)")
    fleet = FleetEnv(body, systems, labels=labels or [False] * len(systems), seed=seed, **settings)
    return fleet, names, labels


def _screen(args) -> dict:
    state = load_checkpoint(args.checkpoint)
    env = state["config"]["env"]
    if "body" not in env:
        raise ConfigError(f"{args.checkpoint}: screening reads fleets of bodies; this checkpoint probed "
                          f"env.kind={env.get('kind')!r} (score it with recipes/score.py)")
    try:
        fleet, names, labels = load_fleet(args.fleet, env, seed=args.seed)
        method = checkpoint_method(state, args.detector)
    except (ValueError, KeyError, FileNotFoundError, ImportError) as e:  # DefectError included
        raise ConfigError(f"{args.fleet}: {e}") from e
    found = screen(fleet, method, args.out, names=names, labels=labels, seed=args.seed, top_k=args.top)
    print(f"{len(names)} systems screened with {args.checkpoint} (iteration {state['iteration']}); "
          f"wrote {Path(args.out) / 'scores.csv'} and ranking.png")
    for name, s, rank in found["top"]:
        print(f"{rank:>5}  {name}  {s:.4g}")
    if found["unstable"].any():
        print(f"unstable while probed (ranked first): {int(found['unstable'].sum())} systems")
    if found["metrics"]:
        print(" ".join(f"{k}={v:.3f}" for k, v in found["metrics"].items()))
    return found


@one_line_errors
def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="intersad", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    commands = parser.add_subparsers(dest="command", required=True)
    s = commands.add_parser("screen", help="rank the systems of a fleet with a trained checkpoint")
    s.add_argument("checkpoint", help="a run's checkpoints/<method>/seed<S>/checkpoint.pt")
    s.add_argument("fleet", help="a directory of MJCF files or a YAML fleet")
    s.add_argument("--out", default="screening", help="where scores.csv and ranking.png go (default: screening)")
    s.add_argument("--top", type=int, default=10, help="how many top ranks to print")
    s.add_argument("--detector", default=None, help="a detector's short name (default: the checkpoint's)")
    s.add_argument("--seed", type=int, default=0, help="seeds the initial states, noise and detector")
    _screen(parser.parse_args(argv))  # returns nothing: a console script exits with main()'s value


if __name__ == "__main__":
    main()
