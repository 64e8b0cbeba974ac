"""Checking a recipe's config before anything is built, and one-line errors for what the user typed.

A recipe declares a rule per key (``{"train.batch_size": integer(min=2), ...}``) and calls
``validate(cfg, rules)`` first; a bad value is a ``ConfigError`` whose message starts with the key
as the user types it on the command line: ``train.batch_size=0: must be an int >= 2``. Wrapped in
``one_line_errors``, a recipe prints that line and exits with status 2 (``HYDRA_FULL_ERROR=1``
shows the traceback instead).
"""

from __future__ import annotations

import functools
import math
import os
import sys
from typing import Callable

from omegaconf import DictConfig, ListConfig, OmegaConf
from omegaconf.errors import InterpolationResolutionError

Rule = Callable[[object], "str | None"]  # the value -> what is wrong with it, or None


class ConfigError(ValueError):
    """A value the user gave (a config key, a file, a defect) that cannot work; the message names it."""


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _bounds(kind: str, min, max, open_min=False, open_max=False) -> str:
    parts = ([f"{'>' if open_min else '>='} {min}"] if min is not None else []) + (
        [f"{'<' if open_max else '<='} {max}"] if max is not None else [])
    return f"must be {kind}" + (" " + " and ".join(parts) if parts else "")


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


def numbers(min_len: int = 1, min: float | None = None) -> Rule:
    def rule(v):
        if (not isinstance(v, (list, tuple, ListConfig)) or len(v) < min_len or not all(_is_number(x) for x in v)
                or (min is not None and any(x < min for x in v))):
            return f"must be a list of at least {min_len} finite number(s)" + (f" >= {min}" if min is not None else "")
    return rule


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
    """
    try:
        missing = sorted(OmegaConf.missing_keys(cfg))  # reads every value, resolving each ${...}
    except InterpolationResolutionError as e:  # e.g. ${env.search}, from an env config that sets none
        raise ConfigError(f"{e.full_key}: {str(e).splitlines()[0]}: set it in the config or on the command") from e
    for key in missing:
        raise ConfigError(f"{key}: must be given (it has no default): add {key}=... to the command")
    for key, rule in rules.items():
        value = OmegaConf.select(cfg, key, default=_MISSING)
        if value is _MISSING:
            raise ConfigError(f"{key}: missing from the config")
        if isinstance(value, (DictConfig, ListConfig)):
            value = OmegaConf.to_container(value, resolve=True)
        problem = rule(value)
        if problem:
            raise ConfigError(f"{key}={_show(value)}: {problem}")
    for check in checks:
        problem = check(cfg)
        if problem:
            raise ConfigError(problem)


_MISSING = object()


def _show(value) -> str:
    return str(value).replace("'", "") if isinstance(value, (list, dict)) else str(value)


def one_line_errors(main: Callable) -> Callable:
    """Put under ``@hydra.main``: a ``ConfigError`` prints ``error: <message>`` and exits with status 2."""

    @functools.wraps(main)
    def wrapped(*args, **kwargs):
        try:
            return main(*args, **kwargs)
        except ConfigError as e:
            if os.environ.get("HYDRA_FULL_ERROR") == "1":
                raise
            print(f"error: {e}", file=sys.stderr)
            sys.exit(2)

    return wrapped


def text(v):
    if not isinstance(v, str) or not v:
        return "must be a non-empty string"


def recipe_rules(*, features) -> dict[str, Rule]:
    """The rules of the plain keys both recipes share (run, train, model sizes, replay, test, logger);
    ``features`` are the names the recipe accepts. The parts (policy, encoder, detector...) are
    checked by their registry's rules."""
    from intersad.tracking import BACKENDS, WANDB_MODES

    positive = number(min=0, open_min=True)
    return {
        "seed": integer(min=0), "run_dir": text, "progress": boolean, "torch_threads": integer(min=1),
        "train.seeds": seeds, "train.num_systems": integer(min=2), "train.batch_size": integer(min=2),
        "train.iterations": integer(min=1), "train.warmup": integer(min=0), "train.lr_model": positive,
        "train.lr_policy": positive, "train.grad_clip": positive, "train.checkpoint_every": integer(min=0),
        "train.select_every": integer(min=0), "train.log_every": integer(min=1), "train.snapshot_every": integer(min=0),
        "model.hidden": integer(min=1), "model.embed_dim": integer(min=1),
        "replay.capacity": integer(min=1), "replay.scratch_dir": optional(text),
        "test.num_systems": integer(min=2), "test.anomaly_ratio": number(min=0, max=1, open_min=True, open_max=True),
        "test.repeats": integer(min=1), "test.seed": integer(min=0),
        "test.feature": choice(*features),
        "logger.backend": choice(*BACKENDS), "logger.mode": choice(*WANDB_MODES), "logger.project": text,
    }


#: the probe search's schedule (``intersad.probe_search.SearchSchedule``), in each recipe that searches
SEARCH_RULES: dict[str, Rule] = {
    "search.initial": integer(min=1), "search.generations": integer(min=0), "search.population": integer(min=1),
    "search.elites": integer(min=1), "search.mutation_std": number(min=0, open_min=True),
}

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
                name = os.path.splitext(os.path.basename(value))[0]
                argv += ["body=mjcf", f"env.body={os.path.abspath(value)}", f"body.name={name}"]
            else:
                argv.append(arg)
        sys.argv[1:] = argv
        return main(*args, **kwargs)

    return wrapped
