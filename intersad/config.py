"""Checking a recipe's config before anything is built, and one-line errors for what the user typed.

A recipe declares a rule per key (``{"train.batch_size": integer(min=2), ...}``) and calls
``validate(cfg, rules)`` first; a bad value is a ``ConfigError`` whose message starts with the key
as the user types it on the command line: ``train.batch_size=0: must be an int >= 2``. Wrapped in
``one_line_errors``, a recipe prints that line and exits with status 2 (``HYDRA_FULL_ERROR=1``
shows the traceback instead). Keys a component's own dataclass checks are checked by building it
(``schedule_check``), sizes against this machine's memory by ``memory_fits``,
and what Hydra itself refuses (an unknown key or preset, a malformed override) by
``checked_overrides``, over ``@hydra.main``, in the same one line.
"""

from __future__ import annotations

import argparse
import dataclasses
import difflib
import functools
import importlib
import inspect
import math
import os
import sys
from pathlib import Path
from typing import Callable

from omegaconf import DictConfig, ListConfig, OmegaConf
from omegaconf.errors import InterpolationResolutionError

Rule = Callable[[object], "str | None"]  # the value -> what is wrong with it, or None


class ConfigError(ValueError):
    """A value the user gave (a config key, a file, a defect) that cannot work; the message names it."""


def flatten(d: dict, prefix: str = ""):
    """``(dotted key, value)`` of every leaf of a nested dict (an empty dict is a leaf)."""
    for k, v in d.items():
        if isinstance(v, dict) and v:
            yield from flatten(v, f"{prefix}{k}.")
        else:
            yield f"{prefix}{k}", v


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _limits(min, max, open_min=False, open_max=False) -> str:  # " >= 0 and < 1", or ""
    parts = ([f"{'>' if open_min else '>='} {min}"] if min is not None else []) + (
        [f"{'<' if open_max else '<='} {max}"] if max is not None else [])
    return " " + " and ".join(parts) if parts else ""


def _bounds(kind: str, min, max, open_min=False, open_max=False) -> str:
    return f"must be {kind}" + _limits(min, max, open_min, open_max)


def integer(min: int | None = None, max: int | None = None) -> Rule:
    text = _bounds("an int", min, max)

    def rule(v):
        if not _is_int(v) or (min is not None and v < min) or (max is not None and v > max):
            return text
    return rule


def number(min: float | None = None, max: float | None = None, open_min: bool = False, open_max: bool = False) -> Rule:
    text = _bounds("a finite number", min, max, open_min, open_max)

    def rule(v):
        if not _is_number(v):
            return text
        if min is not None and (v <= min if open_min else v < min):
            return text
        if max is not None and (v >= max if open_max else v > max):
            return text
    return rule


def choice(*options, why: str = "") -> Rule:
    def rule(v):
        if v not in options:
            return f"must be one of {list(options)}" + (f" ({why})" if why else "")
    return rule


def boolean(v):
    if not isinstance(v, bool):
        return "must be true or false"


def optional(inner: Rule) -> Rule:
    def rule(v):
        return None if v is None else inner(v)
    return rule


def int_list(min_len: int = 0, min: int | None = None) -> Rule:
    def rule(v):
        each = integer(min=min)
        if not isinstance(v, (list, tuple, ListConfig)) or len(v) < min_len or any(each(x) for x in v):
            return f"must be a list of at least {min_len} int(s)" + (f" >= {min}" if min is not None else "")
    return rule


def subset(*options, min_len: int = 0) -> Rule:
    def rule(v):
        if not isinstance(v, (list, tuple, ListConfig)) or len(v) < min_len or any(x not in options for x in v):
            least = f"at least {min_len} " if min_len else ""
            return f"must be a list of {least}entries from {list(options)}"
    return rule


def numbers(min_len: int = 1, min: float | None = None, max: float | None = None, open_min: bool = False) -> Rule:
    each = number(min, max, open_min)
    text = f"must be a list of at least {min_len} finite number(s)" + _limits(min, max, open_min)

    def rule(v):
        if not isinstance(v, (list, tuple, ListConfig)) or len(v) < min_len or any(each(x) for x in v):
            return text
    return rule


# How InterSAD-R tests a trained probe: the recipe's rules, and those a checkpoint's settings are checked by
TESTED_PROBE_RULES = {"test.blank_every": integer(min=0), "test.gains": numbers(min_len=1, min=0, max=1, open_min=True)}


def interval(v):
    """A ``[low, high]`` pair of positive numbers with low <= high."""
    if not (isinstance(v, (list, tuple, ListConfig)) and len(v) == 2 and all(_is_number(x) and x > 0 for x in v)
            and v[0] <= v[1]):
        return "must be [low, high], two positive numbers with low <= high"


def seeds(v):
    """``train.seeds``: a count >= 1 or a non-empty list of distinct ints."""
    if _is_int(v):
        return None if v >= 1 else "must be a count >= 1 or a list of seeds"
    if not isinstance(v, (list, tuple, ListConfig)) or not v or not all(_is_int(s) for s in v) or len(set(v)) != len(v):
        return "must be a count >= 1 or a non-empty list of distinct ints"


def validate(cfg: DictConfig, rules: dict[str, Rule], checks: tuple[Callable[[DictConfig], str | None], ...] = ()):
    """Check every ``key: rule`` of ``rules`` on ``cfg``, then each cross-key ``check(cfg)``.

    Raises ``ConfigError("key=value: what is wrong")`` at the first bad value. A key missing from
    ``cfg``, or left at ``???``, is an error too: a rule exists because the recipe reads the key.
    Rules and checks that are ``deferred`` (they import torch) come after every other.
    """
    try:
        missing = sorted(OmegaConf.missing_keys(cfg))  # reads every value, resolving each ${...}
    except InterpolationResolutionError as e:  # e.g. ${env.search}, from an env config that sets none
        raise ConfigError(f"{e.full_key}: {str(e).splitlines()[0]}: set it in the config or on the command") from e
    for key in missing:
        raise ConfigError(f"{key}: must be given (it has no default): add {key}=... to the command")
    # the plain rules and checks first, then the deferred ones (which import torch: seconds), so that a
    # mistyped plain value is refused before anything heavy is imported
    for late in (False, True):
        for key, rule in rules.items():
            if is_deferred(rule) != late:
                continue
            value = OmegaConf.select(cfg, key, default=_MISSING)
            if value is _MISSING:
                raise ConfigError(f"{key}: missing from the config")
            if isinstance(value, (DictConfig, ListConfig)):
                value = OmegaConf.to_container(value, resolve=True)
            problem = rule(value)
            if problem:
                raise ConfigError(f"{key}={shown(value)}: {problem}")
        for check in checks:
            problem = check(cfg) if is_deferred(check) == late else None
            if problem:
                raise ConfigError(problem)


_MISSING = object()


class _Deferred:
    """A rule or check that ``make()`` builds where it is first used (``deferred``)."""

    def __init__(self, make: Callable[[], Callable]):
        self.make, self.built = make, None

    def __call__(self, value):
        if self.built is None:
            self.built = self.make()
        return self.built(value)


def deferred(make: Callable[[], Callable]) -> Callable:
    """The rule (or check) ``make()`` returns, built where first used: for one that needs a module
    importing torch (a registry's part names, a constant of the fleet's). ``validate`` checks it after
    every plain rule and check, so a mistyped plain value is refused in a second, before the import.

    >>> sen_form = deferred(lambda: choice("norm", "variance"))  # e.g. choice(*intersad.losses.SEN_FORMS)
    >>> sen_form("l1"), is_deferred(sen_form)
    ("must be one of ['norm', 'variance']", True)
    """
    return _Deferred(make)


def is_deferred(rule: Callable) -> bool:
    """Whether ``validate`` checks ``rule`` last: ``deferred``, or marked ``rule.deferred = True`` (a check
    that imports torch itself)."""
    return isinstance(rule, _Deferred) or getattr(rule, "deferred", False) is True


def shown(value) -> str:
    """A value as the command line writes it: lists and mappings without quotes, true and false."""
    if isinstance(value, bool):
        return str(value).lower()
    return str(value).replace("'", "") if isinstance(value, (list, dict)) else str(value)


def one_line_errors(main: Callable) -> Callable:
    """Put under ``@hydra.main``: a ``ConfigError`` prints ``error: <message>`` and exits with status 2."""

    @functools.wraps(main)
    def wrapped(*args, **kwargs):
        try:
            return main(*args, **kwargs)
        except ConfigError as e:
            _exit(e)

    return wrapped


def _exit(error: ConfigError):
    if os.environ.get("HYDRA_FULL_ERROR") == "1":
        raise error
    print(f"error: {' '.join(str(error).split())}", file=sys.stderr)  # one line, whatever the message held
    sys.exit(2)


class ArgumentParser(argparse.ArgumentParser):
    """argparse's parser, but a bad option is a ``ConfigError`` (one line under ``one_line_errors``), not a
    usage screen."""

    def error(self, message):
        raise ConfigError(message)


def text(v):
    if not isinstance(v, str) or not v:
        return "must be a non-empty string"


def recipe_rules(*, features) -> dict[str, Rule]:
    """The rules of the plain keys both recipes share (run, train, model sizes, replay, test, logger);
    ``features`` are the names the recipe accepts (or their rule, a ``deferred`` one). The parts (policy,
    encoder, detector...) are checked by their registry's rules."""

    def tracking():  # its constants' module imports torchrl (seconds)
        from intersad import tracking

        return tracking

    return {
        "seed": integer(min=0), "run_dir": text, "progress": boolean, "torch_threads": integer(min=1),
        "train.seeds": seeds, "train.num_systems": integer(min=2), "train.batch_size": integer(min=2),
        # the rest of train.* is TrainSchedule's (schedule_check); a recipe trains one iteration at least,
        # as a method's checkpoint, which score.py reads, is written at its last
        "train.iterations": integer(min=1),
        "model.hidden": integer(min=1), "model.embed_dim": integer(min=1),
        "replay.capacity": integer(min=1), "replay.scratch_dir": optional(text),
        "test.num_systems": integer(min=2), "test.anomaly_ratio": number(min=0, max=1, open_min=True, open_max=True),
        "test.repeats": integer(min=1), "test.seed": integer(min=0),
        "test.feature": features if callable(features) else choice(*features),
        "logger.backend": deferred(lambda: choice(*tracking().BACKENDS)),
        "logger.mode": deferred(lambda: choice(*tracking().WANDB_MODES)), "logger.project": text,
    }


def _schedule_problem(cls, section: str, values: dict) -> str | None:
    """What ``cls(**values)`` (a schedule dataclass) refuses, as ``section.key=value: what is wrong``."""
    types = {f.name: f.type for f in dataclasses.fields(cls)}
    for name, value in values.items():
        if name not in types:
            return f"{section}.{name}: not a setting of {cls.__name__} (its settings: {', '.join(types)})"
    try:
        cls(**values)
    except ConfigError as e:  # named as typed: "search.elites=30: must be <= search.initial=4"
        return str(e)


def schedule_check(section: str, target: str, *, whole: bool) -> Callable[[DictConfig], str | None]:
    """The check of ``section.*`` by the schedule dataclass ``target`` (``"module:Class"``) itself, built
    as the run builds it, so that a value it refuses is refused up front with its own message. Deferred:
    the class is imported at the first check (it imports torch). ``whole``: the section holds the
    schedule's settings alone (``search``), else its keys are those of the section the dataclass has
    (``train``, which holds fleet sizes too), each required."""

    def check(cfg: DictConfig) -> str | None:
        module, name = target.split(":")
        cls = getattr(importlib.import_module(module), name)
        if whole:
            return _schedule_problem(cls, section, OmegaConf.to_container(cfg[section], resolve=True))
        values = {f.name: OmegaConf.select(cfg, f"{section}.{f.name}", default=_MISSING)
                  for f in dataclasses.fields(cls)}
        missing = [k for k, v in values.items() if v is _MISSING]
        if missing:
            return f"{section}.{missing[0]}: missing from the config"
        return _schedule_problem(cls, section, values)

    check.deferred = True  # imports torch: checked after the plain rules
    check.__name__ = f"{section}_schedule"
    return check


MIN_TEST_ANOMALIES = 5


def enough_test_anomalies(cfg: DictConfig) -> str | None:
    """A test fleet with fewer than ``MIN_TEST_ANOMALIES`` anomalous systems gives a ROC-AUC over a
    handful of ranks: refused, naming both keys."""
    n = round(cfg.test.num_systems * cfg.test.anomaly_ratio)
    if n < MIN_TEST_ANOMALIES:
        return (f"test.num_systems={cfg.test.num_systems} with test.anomaly_ratio={cfg.test.anomaly_ratio}: {n} "
                f"anomalous systems per test fleet, fewer than {MIN_TEST_ANOMALIES}; raise either")


def batch_fits_fleet(cfg: DictConfig) -> str | None:
    if cfg.train.batch_size > cfg.train.num_systems:
        return (f"train.batch_size={cfg.train.batch_size}: must be <= train.num_systems={cfg.train.num_systems} "
                f"(a batch probes that many distinct systems)")


def body_files(main: Callable) -> Callable:
    """Put over ``@hydra.main``: ``body=path/to/robot.xml`` on the command line becomes
    ``body=mjcf env.body=/abs/path/to/robot.xml body.name=robot`` (Hydra's ``body`` group holds
    presets; a file of the user's is not one of them; absolute, so a checkpoint finds it again)."""

    @functools.wraps(main)
    def wrapped(*args, **kwargs):
        argv = []
        for arg in sys.argv[1:]:
            key, sep, value = arg.partition("=")
            if key == "body" and sep and value.endswith(".xml"):
                if not os.path.isfile(value):
                    raise ConfigError(f"{arg}: no such MJCF file ({os.path.abspath(value)})")
                name = os.path.splitext(os.path.basename(value))[0]
                argv += ["body=mjcf", f"env.body={os.path.abspath(value)}", f"body.name={name}"]
            else:
                argv.append(arg)
        sys.argv[1:] = argv
        return main(*args, **kwargs)

    return one_line_errors(wrapped)


def sweep_job(cfg: DictConfig) -> None:
    """Under ``-m`` (a Hydra sweep), each job's ``run_dir`` is a directory of its own: the job's output
    directory, ``hydra.sweep.dir/hydra.sweep.subdir`` (the recipes' configs: ``<run_dir>/<job number>``),
    so that no job resumes another's checkpoints and ``intersad compare`` reads them side by side; a
    ``replay.scratch_dir`` given, the job's buffers go in ``<scratch_dir>/<job number>``. A single run
    keeps its ``run_dir``."""
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    if HydraConfig.initialized() and HydraConfig.get().mode == RunMode.MULTIRUN:
        hydra = HydraConfig.get()
        cfg.run_dir = hydra.runtime.output_dir
        if OmegaConf.select(cfg, "replay.scratch_dir"):
            cfg.replay.scratch_dir = os.path.join(cfg.replay.scratch_dir, str(hydra.sweep.subdir))


def physical_memory() -> int:
    """This machine's RAM in bytes."""
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def human_bytes(n: float) -> str:
    """``n`` bytes written as ``25.3 GB``."""
    for unit in ("B", "KB", "MB", "GB", "TB"):
        if n < 1000 or unit == "TB":
            return f"{n:.3g} {unit}"
        n /= 1000


def system_bytes(horizon: int, obs_dim: int, action_dim: int, physics: int) -> int:
    """What one probed system holds at least: float32 steps (observation and next observation, action,
    reward and flags) and its simulation state."""
    return horizon * 4 * (2 * obs_dim + action_dim + 4) + physics


def fleet_too_big(num_systems: int, horizon: int, sizes: tuple[int, int, int]) -> str | None:
    """What is wrong with probing ``num_systems`` systems of ``sizes`` (observation and action sizes,
    simulation bytes) at once where they would not fit in this machine's RAM, else None."""
    need, have = num_systems * system_bytes(horizon, *sizes), physical_memory()
    if need > have:
        return (f"the fleet would hold at least {human_bytes(need)} in memory, more than this machine's "
                f"{human_bytes(have)}")


def memory_fits(sizes: Callable[[DictConfig], tuple[int, int, int]]) -> Callable[[DictConfig], str | None]:
    """A check refusing fleet and replay sizes whose memory would exceed this machine's RAM, before
    anything is built (else a run fails allocating after hours of training), naming the largest part.

    ``sizes(cfg)``: one system's observation and action sizes and the bytes of its simulation state.
    The estimate is from below, so that nothing that fits is refused: ``system_bytes`` for each system
    of the test fleet and of a training fleet (each probed whole at some point), and the
    trajectories the replay fills (at most ``train.iterations x train.batch_size``)."""

    def check(cfg):
        obs, act, physics = sizes(cfg)
        horizon = cfg.env.horizon
        system = system_bytes(horizon, obs, act, physics)
        parts = {"test.num_systems": cfg.test.num_systems * system, "train.num_systems": cfg.train.num_systems * system,
                 "replay.capacity": min(cfg.replay.capacity, cfg.train.iterations * cfg.train.batch_size)
                 * horizon * 4 * (obs + act)}
        need, have = sum(parts.values()), physical_memory()
        if need > have:
            key = max(parts, key=parts.get)
            return (f"{key}={OmegaConf.select(cfg, key)}: the run would hold at least {human_bytes(need)} in "
                    f"memory (fleets' trajectories and simulation states, replay), more than this machine's "
                    f"{human_bytes(have)}")

    return check


def checked_overrides(config_path: str, config_name: str = "config", rules: dict | None = None,
                      hints: dict[str, str] | None = None) -> Callable:
    """Put over ``@hydra.main`` (with its ``config_path`` and ``config_name``): the command line's
    overrides are composed first, and what Hydra would refuse in several lines (or accept though the
    run would not read it) is one line ``error: <override as typed>: ...``, status 2.

    Refused: an unknown key (with the closest known one), ``+key=value`` or ``++key=value`` adding a
    key the config does not have (except inside a value a recipe rule reads whole, such as
    ``+proxy.surrogates.lof=batch_iforest``), a section replaced by a value (``train=3``), an
    unknown option of a config group (``hints``: what else the group accepts), and Hydra's own
    errors (a malformed override, a sweep without ``--multirun``...). Any ``-`` flag (``--help``,
    ``-m``, ``--cfg``...) leaves the command to Hydra unchecked, as do ``hydra.*`` overrides.
    ``rules``: the recipe's ``validate`` rules, whose keys hold whole values."""
    hints = hints or {}
    whole = set(rules or ())

    def decorator(main: Callable) -> Callable:
        directory = Path(inspect.unwrap(main).__code__.co_filename).parent / config_path

        @functools.wraps(main)
        def wrapped(*args, **kwargs):
            argv = sys.argv[1:]
            if not any(a.startswith("-") for a in argv):
                _check_overrides(directory.resolve(), config_name, argv, whole, hints)
            return main(*args, **kwargs)

        return one_line_errors(wrapped)

    return decorator


def _check_overrides(directory: Path, config_name: str, argv: list[str], whole: set, hints: dict) -> None:
    from hydra import compose, initialize_config_dir
    from hydra.core.override_parser.overrides_parser import OverridesParser

    parser = OverridesParser.create()
    groups = {p.name: sorted(f.stem for f in p.glob("*.yaml")) for p in directory.iterdir() if p.is_dir()}
    overrides = []
    for line in argv:
        try:
            override = parser.parse_overrides([line])[0]
        except Exception as e:  # OverrideParseException
            raise ConfigError(f"{line}: {_hydra_message(e)}") from e
        if override.key_or_group.split(".")[0].split("/")[0] == "hydra":
            continue  # Hydra's own settings: Hydra checks them
        overrides.append(override)
    for o in overrides:
        if o.key_or_group in groups and not o.is_delete() and not o.is_sweep_override() \
                and o.value() is not None and str(o.value()) not in groups[o.key_or_group]:
            hint = f", {hints[o.key_or_group]}" if o.key_or_group in hints else ""
            raise ConfigError(f"{o.input_line}: unknown {o.key_or_group}; shipped: "
                              f"[{', '.join(groups[o.key_or_group])}]{hint}")

    def composed(lines):
        with initialize_config_dir(str(directory), version_base=None):
            return compose(config_name, overrides=lines)

    lines = [o.input_line for o in overrides]
    try:
        base = composed([o.input_line for o in overrides if o.key_or_group in groups])
    except Exception as e:  # ConfigCompositionException and the like: name the first override that fails
        raise ConfigError(_first_failing(composed, lines, e)) from e
    plain = OmegaConf.to_container(base, resolve=False)  # once: every override is looked up in it
    for o in overrides:
        key = o.key_or_group
        if key in groups or o.is_delete():
            continue
        inside_whole, adds = any(key.startswith(k + ".") for k in whole), o.is_add() or o.is_force_add()
        node = _node(plain, key)
        if node is _MISSING and not (adds and inside_whole):
            close = difflib.get_close_matches(key, _paths(plain), n=1, cutoff=0.6)
            owner = next((k for k in whole if key.startswith(k + ".")), None)
            hint = (f" (did you mean {close[0]}?)" if close else "") + (
                f"; {owner} is a mapping of your own: +{o.input_line.lstrip('+')} adds the key" if owner else "")
            raise ConfigError(f"{o.input_line}: no key {key} in the config{hint}")
        if isinstance(node, dict) and key not in whole and not inside_whole and not adds:
            raise ConfigError(f"{o.input_line}: {key} is a section of the config ({', '.join(list(node)[:4])}...), "
                              f"not a value: set its keys ({key}.<key>=...)")
    try:
        composed(lines)
    except Exception as e:
        raise ConfigError(_first_failing(composed, lines, e)) from e


def _node(cfg: dict, key: str):
    """The value at dotted ``key`` of ``cfg`` (a config as ``OmegaConf.to_container(resolve=False)``
    gives it: a ``???`` or an interpolation as written), or ``_MISSING`` if there is no such key."""
    node = cfg
    for part in key.split("."):
        if isinstance(node, dict) and part in node:
            node = node[part]
        elif isinstance(node, list) and part.isdigit() and int(part) < len(node):
            node = node[int(part)]
        else:
            return _MISSING
    return node


def _paths(cfg, prefix: str = "") -> list[str]:  # every dotted key of a container's mappings
    out = []
    if isinstance(cfg, dict):
        for k, v in cfg.items():
            out.append(prefix + str(k))
            out += _paths(v, f"{prefix}{k}.")
    return out


def _hydra_message(error: Exception) -> str:
    lines = [line.strip() for line in str(error).splitlines()]
    kept = [line for line in lines if line and not line.startswith(("full_key:", "object_type=", "See https://"))]
    return "; ".join(kept)[:400] or type(error).__name__


def _first_failing(composed: Callable, lines: list[str], error: Exception) -> str:
    for i in range(len(lines)):
        try:
            composed(lines[: i + 1])
        except Exception as e:
            return f"{lines[i]}: {_hydra_message(e)}"
    return f"{' '.join(lines)}: {_hydra_message(error)}"
