"""The ``intersad`` command (``pip install -e .`` puts it on the PATH).

    intersad screen CHECKPOINT FLEET [--out DIR] [--top 10] [--detector NAME] [--seed 0] [--diagnose]

Probes every system of FLEET once with the checkpoint's probe, scores them with its detector
(fitted on FLEET), and writes ``DIR/scores.csv`` (system, score, rank, flagged, unstable[, label];
flagged: 1 where the detector's own threshold, its contamination share, flags it) and
``DIR/ranking.png`` (DIR: ``--out``, default ``screening/<FLEET's name>`` beside the checkpoint);
prints the top ranks, how many were flagged, and ROC-AUC / AP when FLEET has labels. FLEET is

- a directory of MJCF files, one system each (its file name is its name), and optionally a
  ``labels.csv`` (``system,label`` rows, label 1 = known anomalous); every file must compile to the
  sizes of the body the checkpoint was trained on (parameters may differ, elements may not);
- or a YAML fleet: a body (default: the checkpoint's) and its systems, each the nominal body, a
  shipped defect's name or a list of edits (as ``env.defect``), optionally repeated and labelled::

      body: path/to/robot.xml
      systems:
        - {name: nominal, repeat: 90}
        - {name: worn, repeat: 10, label: 1, defect: [{kind: actuator, field: gear, names: [hip], scale: 0.8}]}

  A label is 0 or 1 (true / false); systems left unlabelled are ranked but not in the metrics.

With ``--diagnose`` the flagged systems are diagnosed (``intersad.diagnosis``): ``DIR/diagnosis.csv``
(system, rank, cause, change, confidence, alternatives; the flagged group's row first) and
``DIR/diagnosis.png`` (the group's most likely causes and their estimated changes).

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
from intersad.config import TESTED_PROBE_RULES, ArgumentParser, ConfigError, fleet_too_big, one_line_errors
from intersad.diagnosis import CONFIDENT
from intersad.evaluation import Method
from intersad.fleet import FleetEnv, compile_system
from intersad.screening import screen
from intersad.steadiness import tested_probe

PROBE_SETTINGS = ("horizon", "obs_noise", "reset", "mass", "control_timestep", "backend")


def checkpoint_method(state: dict, detector=None) -> Method:
    """The method a checkpoint holds: its policy, encoder (a trained loop's) and detector, which is
    ``detector`` if given, else the one its probe search chose, else its run's ``test.detector``."""
    config, modules = state["config"], registry.restore(state)
    chosen = state["extra"].get("detector")
    if detector is None and chosen is not None:  # a search's choice among its run's proxy.readers or .detectors
        proxy = config.get("proxy", {})
        candidates = [*(proxy.get("readers") or []), *proxy.get("detectors", [])]
        detector = next((d for d in candidates if registry.key(d) == chosen), chosen)
    detector = config["test"]["detector"] if detector is None else detector
    if "policy" not in modules:
        raise ConfigError("the checkpoint holds no policy to probe with")
    # InterSAD-R's trained probe is tested with its blank pages, at its gain (chosen again: label-free, seeded);
    # a checkpoint without them (InterSAD-T's, an older one) is tested as trained
    settings = {name: config["test"].get(name, default) for name, default in (("blank_every", 0), ("gains", [1.0]))}
    for name, value in settings.items():
        problem = TESTED_PROBE_RULES[f"test.{name}"](value)
        if problem:
            raise ConfigError(f"the checkpoint's test.{name}={value!r}: {problem}")
    tested, _, _ = tested_probe(modules["policy"], settings["blank_every"], settings["gains"],
                                lambda: registry.calibration_fleet(config), config.get("seed", 0))
    return Method("checkpoint", tested, registry.build("detector", detector), config["test"]["feature"],
                  encoder=modules.get("model_loss.encoder"))  # a searched probe has none


LABELS = "0 or 1 (or true/false), or left out (unlabelled)"
CSV_LABELS = {"0": False, "1": True, "false": False, "true": True, "": None}


def _label(value, where: str) -> bool | None:
    """A system's label as written: 0 / 1, true / false, or None (unlabelled)."""
    if value is None or isinstance(value, bool):
        return value
    if isinstance(value, int) and value in (0, 1):
        return bool(value)
    raise ConfigError(f"{where}={value}: must be {LABELS}")


def _labels_csv(path: Path, names: list[str]) -> list[bool | None] | None:
    if not path.is_file():
        return None
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        if not {"system", "label"} <= set(reader.fieldnames or ()):
            raise ConfigError(f"{path.name}: columns {reader.fieldnames}; a labels file has a header system,label")
        rows = {}
        for line, row in enumerate(reader, start=2):
            name, text = row["system"], (row["label"] or "").strip()
            where = f"{path.name}: line {line} ({name}) label"
            if name not in names:
                raise ConfigError(f"{where}: no system {name!r} in the fleet (its files: {names[:5]}...)")
            if name in rows:
                raise ConfigError(f"{where}: {name!r} labelled twice")
            if text.lower() not in CSV_LABELS:
                raise ConfigError(f"{where}={text}: must be 0 or 1 (or true/false), or empty (unlabelled)")
            rows[name] = CSV_LABELS[text.lower()]
    missing = [n for n in names if n not in rows]
    if missing:
        raise ConfigError(f"{path.name}: no row for systems {missing[:5]} (rows: system,label; an empty label: "
                          f"unlabelled)")
    return [rows[n] for n in names]


def _yaml_fleet(path: Path) -> dict:
    import yaml

    try:
        spec = OmegaConf.to_container(OmegaConf.load(path), resolve=True)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        raise ConfigError(f"not valid YAML{where}: {getattr(e, 'problem', None) or e}") from e
    except Exception as e:  # OmegaConf's own: an interpolation that does not resolve...
        raise ConfigError(f"cannot read it: {' '.join(str(e).split())[:300]}") from e
    if not isinstance(spec, dict) or not isinstance(spec.get("systems"), list) or not spec["systems"]:
        raise ConfigError("a YAML fleet is a mapping with a non-empty list 'systems' (and optionally 'body')")
    unknown = sorted(set(spec) - {"body", "systems"})
    if unknown:
        raise ConfigError(f"{unknown[0]}: unknown key (a YAML fleet has body and systems)")
    return spec


def load_fleet(path: str | os.PathLike, env: dict, seed: int = 0
               ) -> tuple[FleetEnv, list[str], list[bool | None] | None]:
    """The fleet ``path`` describes (a directory of MJCF files or a YAML file), probed under ``env``'s
    settings: ``(fleet, names, labels or None)``; a label is None for a system left unlabelled (the
    metrics read the labelled ones). A bad entry is a ``ConfigError`` naming it within the file,
    ``systems[3].repeat=five: must be an int >= 1`` (``intersad screen`` puts the file's path first)."""
    path = Path(path)
    settings = {k: env[k] for k in PROBE_SETTINGS if k in env}
    if path.is_dir():
        files = sorted(path.glob("*.xml"))
        if len(files) < 2:
            raise ConfigError(f"{len(files)} MJCF files (*.xml); a fleet to screen needs >= 2")
        trained = env["body"]  # a name, a path, or {path, sensors, reward_sensor}: each file read alike
        options = {k: v for k, v in trained.items() if k != "path"} if isinstance(trained, dict) else {}
        body = registry.body(trained)
        systems = [registry.body({**options, "path": str(f)}) for f in files]
        names = [f.stem for f in files]
        labels = _labels_csv(path / "labels.csv", names)
    elif path.is_file():
        spec = _yaml_fleet(path)
        body_value = spec.get("body", env["body"])
        if isinstance(body_value, str) and not os.path.isabs(body_value) and body_value not in registry.BODIES:
            body_value = str(path.parent / body_value)  # a file named relative to the fleet file
        try:
            body = registry.body(body_value)
        except (ValueError, FileNotFoundError, KeyError, TypeError) as e:
            raise ConfigError(f"body={spec.get('body', body_value)}: {e}") from e
        systems, names, labels, owner = [], [], [], {}
        sizes, total = registry.system_sizes({**settings, "body": body}), 0
        for i, entry in enumerate(spec["systems"]):
            where = f"systems[{i}]"
            entry = {} if entry is None else entry
            if not isinstance(entry, dict):
                raise ConfigError(f"{where}={entry}: must be a mapping {{name, repeat, label, defect}}")
            unknown = sorted(set(entry) - {"name", "repeat", "label", "defect"})
            if unknown:
                raise ConfigError(f"{where}.{unknown[0]}: unknown key (a system has name, repeat, label, defect)")
            repeat = entry.get("repeat", 1)
            if not isinstance(repeat, int) or isinstance(repeat, bool) or repeat < 1:
                raise ConfigError(f"{where}.repeat={repeat}: must be an int >= 1")
            total += repeat
            problem = fleet_too_big(total, env.get("horizon", 1), sizes)
            if problem:
                raise ConfigError(f"{where}.repeat={repeat}: {total} systems: {problem}")
            name = entry.get("name", f"system{i}")
            if not isinstance(name, (str, int)) or isinstance(name, bool) or str(name) == "":
                raise ConfigError(f"{where}.name={name}: must be a non-empty string")
            label = _label(entry.get("label"), f"{where}.label")
            try:
                defect = registry.defect(entry["defect"], body.name) if entry.get("defect") is not None else None
                compile_system(body, defect, settings.get("mass", "density"))  # an edit the body cannot take
            except (ValueError, KeyError, TypeError) as e:  # DefectError included
                raise ConfigError(f"{where}.defect: {e}") from e
            for r in range(repeat):
                system = str(name) if repeat == 1 else f"{name}_{r}"
                if system in owner:
                    raise ConfigError(f"{where}.name={name}: system {system!r} is named by systems[{owner[system]}] "
                                      f"too; names must be unique (a repeated entry's are name_0, name_1...)")
                owner[system] = i
                systems.append(defect)
                names.append(system)
                labels.append(label)
        if len(systems) < 2:
            raise ConfigError(f"{len(systems)} system; a fleet to screen needs >= 2")
        labels = None if all(x is None for x in labels) else labels
    else:
        raise ConfigError("no such fleet (a directory of MJCF files or a YAML file)")
    fleet = FleetEnv(body, systems, labels=[bool(x) for x in labels or [False] * len(systems)], seed=seed, **settings)
    return fleet, names, labels


def detector_option(value: str | None, option: str = "--detector"):
    """A ``--detector`` as typed: a short name, or ``{name: iforest, n_estimators: 300}`` /
    ``{_target_: module.Class, ...}`` (read as the command line of a recipe reads a value); checked as
    the config's detectors are."""
    if value is None:
        return None
    from hydra.core.override_parser.overrides_parser import OverridesParser

    try:
        detector = OverridesParser.create().parse_overrides([f"detector={value}"])[0].value()
    except Exception as e:  # OverrideParseException
        raise ConfigError(f"{option}={value}: not a name or a mapping {{name: ..., arg: ...}}: "
                          f"{str(e).splitlines()[0]}") from e
    problem = registry.rule("detector")(detector)
    if problem:
        raise ConfigError(f"{option}={value}: {problem}")
    return detector


def default_out(checkpoint, fleet) -> Path:
    """``intersad screen``'s ``--out`` left out: ``screening/<the fleet's name>`` beside the checkpoint
    (``<run>/checkpoints/<method>/seed<S>/screening/fleet`` for ``fleet.yaml`` or a directory ``fleet/``),
    as ``recipes/score.py`` writes ``scores/`` beside it; one folder per fleet screened."""
    fleet = Path(fleet).resolve()
    return Path(checkpoint).parent / "screening" / (fleet.stem if fleet.is_file() else fleet.name or "fleet")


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
    out = default_out(args.checkpoint, args.fleet) if args.out is None else Path(args.out)
    diagnosis = None
    if args.diagnose:  # the response curves of every candidate cause on the fleet's nominal body, under the probe
        from intersad.diagnosis import Diagnosis

        diagnosis = Diagnosis(fleet.body, method.policy(0), feature=method.feature, encoder=method.encoder,
                              **{k: env[k] for k in PROBE_SETTINGS if k in env})
    found = screen(fleet, method, out, names=names, labels=labels, seed=args.seed, top_k=args.top, diagnosis=diagnosis)
    print(f"{len(names)} systems screened with {args.checkpoint} (iteration {state['iteration']}); "
          f"wrote {out / 'scores.csv'} and {out / 'ranking.png'}")
    flagged = dict(zip(found["systems"], found["flagged"]))
    for name, s, rank in found["top"]:
        print(f"{rank:>5}  {name}  {s:.4g}" + ("  flagged" if flagged[name] else ""))
    rule = ""
    if found["threshold"] is not None:  # the detector's own: the (1 - contamination) quantile of the scores
        share = method.detector.get_params().get("contamination")
        rule = f": score above the detector's threshold {found['threshold']:.4g}" + (
            "" if share is None else f" (contamination={share})")
    print(f"flagged: {int(found['flagged'].sum())} of {len(names)} systems{rule}")
    if found["unstable"].any():
        print(f"unstable while probed (ranked first): {int(found['unstable'].sum())} systems")
    if found["metrics"]:
        print(" ".join(f"{k}={v:.3f}" for k, v in found["metrics"].items()))
    if args.diagnose:
        _print_diagnosis(found.get("diagnosis"), out)
    return found


def _print_diagnosis(diagnosis, out: Path) -> None:
    if diagnosis is None:
        print("diagnosis: no system flagged, nothing to diagnose")
        return
    group, each = diagnosis["group"], diagnosis["systems"]
    print(f"diagnosis of the {len(each)} flagged (wrote {out / 'diagnosis.csv'} and {out / 'diagnosis.png'}): "
          f"{group} (confidence {group.confidence:.3f}); runner-up causes: "
          + "; ".join(str(c) for c in group.causes[1:3]))
    single = sum(f.single_cause for f in each.values())
    print(f"  {single} of them with a single cause of their own, {len(each) - single} with none "
          f"(confidence < {CONFIDENT})")


def _compare(args) -> dict:
    """``intersad compare RUN_DIR [RUN_DIR ...]``: the table (``intersad.compare``) printed, compare.png written."""
    from intersad.compare import compare, plot

    if args.out is not None and Path(args.out).exists() and not Path(args.out).is_dir():
        raise ConfigError(f"--out={args.out}: a file, not a directory (compare.png goes in it)")
    found = compare(args.runs)
    print(found["table"])
    out = Path(args.out) if args.out is not None else Path(found["runs"][0]).resolve().parent
    print(f"\nwrote {plot(found, out / 'compare.png')}")
    return found


@one_line_errors
def main(argv=None) -> None:
    parser = ArgumentParser(prog="intersad", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    from intersad import __version__  # the installed distribution's (importlib.metadata)

    parser.add_argument("--version", action="version", version=f"intersad {__version__}")
    commands = parser.add_subparsers(dest="command", required=True)
    s = commands.add_parser("screen", help="rank the systems of a fleet with a trained checkpoint")
    s.add_argument("checkpoint", help="a run's checkpoints/<method>/seed<S>/checkpoint.pt")
    s.add_argument("fleet", help="a directory of MJCF files or a YAML fleet")
    s.add_argument("--out", default=None, help="where scores.csv and ranking.png go (default: screening/<FLEET's "
                   "name> beside the checkpoint, e.g. checkpoints/intersad_t/seed0/screening/fleet)")
    s.add_argument("--top", type=int, default=10, help="how many top ranks to print")
    s.add_argument("--detector", default=None, help="a detector's short name or {name: iforest, n_estimators: 300} "
                   "or {_target_: ...} (default: the checkpoint's)")
    s.add_argument("--seed", type=int, default=0, help="seeds the initial states, noise and detector")
    s.add_argument("--diagnose", action="store_true", help="say what is wrong with the flagged systems, as a "
                   "group and one by one (which parameter of the nominal body, changed how much): diagnosis.csv "
                   "and diagnosis.png beside scores.csv")
    c = commands.add_parser("compare", help="runs' results side by side: a markdown table and compare.png")
    c.add_argument("runs", nargs="+", metavar="RUN_DIR", help="run directories or their results.json, or a "
                   "sweep's directory (-m: its jobs DIR/0, DIR/1 ...)")
    c.add_argument("--out", default=None, help="where compare.png goes (default: the first run's parent, a "
                   "sweep's directory)")
    args = parser.parse_args(argv)
    if args.command == "compare":
        _compare(args)
        return
    if args.top < 1:
        raise ConfigError(f"--top={args.top}: must be an int >= 1")
    if args.seed < 0:
        raise ConfigError(f"--seed={args.seed}: must be an int >= 0")
    if args.out is not None and Path(args.out).exists() and not Path(args.out).is_dir():
        raise ConfigError(f"--out={args.out}: a file, not a directory (scores.csv and ranking.png go in it)")
    args.detector = detector_option(args.detector)
    found = _screen(args)
    if 0 < found["labelled"] < len(found["systems"]):  # partly labelled: say what the metrics read
        print(f"metrics over the {found['labelled']} labelled systems of {len(found['systems'])}"
              + ("" if found["metrics"] else ": one class only among them, none computed"))
    # returns nothing: a console script exits with main()'s value


if __name__ == "__main__":
    main()
