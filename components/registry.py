"""Every swappable part by name: the one place where a config's short names become objects.

A config gives a part as

- a short name: ``model.encoder: gru``, ``test.detector: lof``, ``env.body: walker``;
- a short name with arguments: ``test.detector: {name: iforest, n_estimators: 300}``;
- Hydra's ``_target_`` with arguments, for a part of the user's own:
  ``test.detector: {_target_: pyod.models.ecod.ECOD, contamination: 0.05}`` (``hydra.utils.instantiate``).

``build(part, value, **context)`` makes the object. The context is what only the recipe knows
(an encoder's ``obs_dim``, ``action_dim``...); it is passed to a ``_target_`` too, so a class of
the user's own takes the same arguments as the shipped ones (``CONTEXT`` lists them per part).
``rule(part)`` is the config rule (``intersad/config.py``) that refuses an unknown name, an argument
the part does not take or a ``_target_`` that does not import, before anything trains.

Bodies and defects accept more: a body may be the path of an MJCF file
(``components.bodies.mjcf_body``), a defect a list of edits (``intersad.defect_edits.defect_from_config``);
``make_fleet`` builds a fleet from an ``env`` config section.

The framework (``intersad/``) takes built objects only: it never imports this package.
"""

from __future__ import annotations

import functools
import importlib
import inspect
import json
import os
from typing import Any, Callable, Mapping

import mujoco
import numpy as np
import torch
from omegaconf import DictConfig, ListConfig, OmegaConf

from components import bodies, defects, detectors, encoders, policies, users
from intersad import fleet as fleets
from intersad.body_contract import Body
from intersad.config import ConfigError
from intersad.defect_edits import Defect, DefectError, as_defect
from intersad.detectors import seeded
from intersad.probes import OpenLoopSequence
from intersad.reward_anomalies import RewardBias, RewardScale
from intersad.systems_env import choose_anomalous

BODIES: dict[str, Body] = {b.name: b for b in (bodies.CHEETAH, bodies.WALKER, bodies.HOPPER, bodies.QUADRUPED,
                                                bodies.ANT)}
#: body -> the defect its test fleets carry unless ``env.defect`` says otherwise
DEFAULT_DEFECT: dict[str, str] = {"cheetah": "thick_cheetah", "walker": "thick_walker", "hopper": "thick_hopper",
                                  "quadruped": "thick_quadruped", "ant": "thick_ant"}
#: the unseen-defect set (``components/defects.py``): name -> (body, defect)
UNSEEN_DEFECTS: dict[str, tuple[str, Defect]] = {d.name: (body, d) for body, d in defects.UNSEEN}
#: the single-part defect set (``components/defects.py``): name -> (body, defect)
SINGLE_PART_DEFECTS: dict[str, tuple[str, Defect]] = {d.name: (body, d) for body, d in defects.SINGLE_PART}
#: the defect sets the benchmarks run (``--set``): name -> {defect name: (body, defect)}
DEFECT_SETS: dict[str, dict[str, tuple[str, Defect]]] = {"unseen": UNSEEN_DEFECTS, "single_part": SINGLE_PART_DEFECTS}
DEFECTS: dict[str, Defect] = {**{d.name: d for d in defects.THICK},
                              **{n: d for named in DEFECT_SETS.values() for n, (_, d) in named.items()}}

#: name -> a class, or "module:Class" for an optional package's (imported when used)
DETECTORS: dict[str, type | str] = {
    "iforest": detectors.IForest, "lof": detectors.LOF, "ocsvm": detectors.OCSVM, "knn": detectors.KNN,
    "batch_iforest": detectors.BatchIForest,  # the sensitivity proxy's stand-in for iforest (proxy.surrogates)
    # PyOD, with pip install -e ".[pyod]"
    "ecod": "pyod.models.ecod:ECOD", "copod": "pyod.models.copod:COPOD", "hbos": "pyod.models.hbos:HBOS",
    "pyod_knn": "pyod.models.knn:KNN", "pca": "pyod.models.pca:PCA", "deepsvdd": detectors.DeepSVDD,
}
#: how a detector's rows are named in the tables ("RS-iForest"); a detector not listed: its class name
DETECTOR_LABELS = {"iforest": "iForest", "lof": "LOF", "ocsvm": "OCSVM", "ecod": "ECOD", "copod": "COPOD",
                   "hbos": "HBOS", "knn": "kNN", "pyod_knn": "PyOD-KNN", "pca": "PCA", "deepsvdd": "DeepSVDD",
                   "batch_iforest": "BatchIForest"}
#: sequence models of encoders and decoders
ENCODERS: dict[str, type] = {"lstm": encoders.LSTMSeq, "gru": encoders.GRUSeq, "mlp": encoders.MLPSeq,
                             "transformer": encoders.TransformerSeq}
POLICIES: dict[str, Callable] = {"mlp": policies.make_policy}
REWARD_ANOMALIES: dict[str, type] = {"scale": RewardScale, "bias": RewardBias}
USERS: dict[str, type] = {"synthetic": users.SyntheticUsersEnv, "virtualtaobao": users.VirtualTaobaoEnv}
#: open-loop probes, as a checkpoint rebuilds them before loading the sequence (``OpenLoopSequence.build_spec``)
PROBES: dict[str, Callable] = {
    "open_loop": lambda horizon, action_dim: OpenLoopSequence(torch.zeros(horizon, action_dim))}

# part -> (short names, how a short name's entry makes the object from the build's args and keywords)
_PARTS: dict[str, tuple[Mapping, Callable]] = {
    "detector": (DETECTORS, lambda entry, args, kw: _import(entry)(*args, **kw)),
    "encoder": (ENCODERS, lambda entry, args, kw: encoders.make_encoder(entry, *args, **kw)),
    "decoder": (ENCODERS, lambda entry, args, kw: encoders.make_decoder(entry, *args, **kw)),
    "policy": (POLICIES, lambda entry, args, kw: entry(*args, **{**kw, "hidden": tuple(kw.get("hidden", (400, 300)))})),
    "reward_anomaly": (REWARD_ANOMALIES, lambda entry, args, kw: entry(*args, **kw)),
    "users": (USERS, lambda entry, args, kw: users.make_users(entry, *args, **kw)),
    "probe": (PROBES, lambda entry, args, kw: entry(*args, **kw)),
}
#: the arguments the recipes pass at build time (by keyword, reward anomalies by position), which a
#: ``_target_`` receives as well
CONTEXT = {
    "detector": (),
    "encoder": ("obs_dim", "action_dim", "hidden", "embed_dim", "horizon"),
    "decoder": ("obs_dim", "action_dim", "hidden", "embed_dim", "horizon", "target"),
    "policy": ("obs_dim", "action_dim"),
    "probe": ("horizon", "action_dim"),
    "reward_anomaly": ("anomalous", "strength"),
    "users": ("num_users", "anomaly_ratio", "fake_click_ratio", "num_probe", "horizon", "seed", "weights_dir",
              "obs_noise"),
}


def _import(entry):
    """A registry entry's class or function ("module:Class" imported now)."""
    if not isinstance(entry, str):
        return entry
    module, name = entry.split(":")
    try:
        return getattr(importlib.import_module(module), name)
    except ImportError as e:
        package = module.split(".")[0]
        raise ImportError(f"{name} needs the optional package {package!r}: pip install -e \".[{package}]\" "
                          f"({e})") from None


def _plain(value):
    return OmegaConf.to_container(value, resolve=True) if isinstance(value, (DictConfig, ListConfig)) else value


def _split(part: str, value) -> tuple[str | None, dict]:
    """(short name or None for a ``_target_``, arguments) of a part's config value."""
    value = _plain(value)
    if isinstance(value, str):
        return value, {}
    if isinstance(value, Mapping) and ("name" in value) != ("_target_" in value):
        kw = dict(value)
        return kw.pop("name", None), kw
    raise ValueError(f"a {part} is a short name, {{name: NAME, ...arguments}} or {{_target_: module.Class, ...}}")


def build(part: str, value, *args, **context) -> Any:
    """The ``part`` ("detector", "encoder", ...) that the config ``value`` describes, given what the
    recipe knows (``args``, ``context``: see ``CONTEXT``)."""
    names, make = _PARTS[part]
    name, kw = _split(part, value)
    if name is None:
        from hydra.utils import instantiate

        built = instantiate(kw, *args, _convert_="all", **context)
    elif name not in names:
        raise KeyError(f"unknown {part} {name!r}; short names: {sorted(names)}, or {{_target_: module.Class}}")
    else:
        built = make(names[name], args, {**kw, **context})
    if isinstance(built, torch.nn.Module) and not args:
        # how to build it again: a checkpoint stores this beside the weights, never the module itself
        built.build_spec = {"part": part, "value": _plain(value), "context": dict(context)}
    return built


def restore(state: dict, names=("policy", "model_loss.encoder")) -> dict[str, torch.nn.Module]:
    """The modules ``names`` of a checkpoint (``intersad.checkpoint.load_checkpoint``'s dict) that it
    holds: each rebuilt from how it was built (``state["builds"]``) and loaded with its weights."""
    out = {}
    for path in names:
        spec = state["builds"].get(path)
        if spec is None:  # a part inside its module: InterSAD-R's policy inside its exploration noise (policy.module.0)
            inside = [s for p, s in state["builds"].items()
                      if p.startswith(f"{path}.") and s["part"] == path.rsplit(".", 1)[-1]]
            spec = inside[0] if len(inside) == 1 else None  # its "weights" prefix is already within state_dicts[path]
        if spec is None:
            continue
        try:
            module = build(spec["part"], spec["value"], **spec["context"])
            prefix = spec["weights"]
            module.load_state_dict({k[len(prefix):]: v for k, v in state["state_dicts"][path.split(".")[0]].items()
                                    if k.startswith(prefix)})
        except Exception as e:  # a class changed since, an edited file
            raise ConfigError(f"the checkpoint's {path} ({spec.get('value')}) does not rebuild: "
                              f"{' '.join(str(e).split())[:300]}") from e
        out[path] = module
    return out


def key(value) -> str:
    """A part's name in a run's records: its short name, or its ``_target_``."""
    name, kw = _split("detector", value)
    return kw["_target_"] if name is None else name


def named_detectors(values, name=None) -> dict:
    """``{name(value): detector}`` of a list of detector config values: by ``key`` (``proxy.detectors``,
    whose choice a search records) or by ``label`` (the rows of ``baselines.detectors``); names must differ."""
    name = name or key
    out = {name(v): build("detector", v) for v in values}
    if len(out) != len(values):
        raise ValueError(f"detectors {[name(v) for v in values]}: each may appear once")
    return out


def label(value) -> str:
    """How a detector's rows are named: ``DETECTOR_LABELS``, else the class name (``ECOD``)."""
    name, kw = _split("detector", value)
    if name is not None:
        return DETECTOR_LABELS.get(name, name)
    return kw["_target_"].rsplit(".", 1)[-1]


def rule(part: str, many: bool = False, min_len: int = 1):
    """The config rule of a ``part`` key (a list of them with ``many``): names known, arguments accepted."""

    def one(value):
        try:
            name, kw = _split(part, value)
        except ValueError as e:
            return str(e)
        names = _PARTS[part][0]
        if name is None:
            target = kw.pop("_target_")
            try:
                from hydra.utils import get_object

                target = get_object(target)
            except Exception as e:  # ImportError or hydra's own, for a path that names nothing
                return f"_target_ {target!r} does not import: {' '.join(str(e).split())[:200]}"
        elif name not in names:
            return f"unknown {part} {name!r}; short names: {sorted(names)}, or {{_target_: module.Class, ...}}"
        else:
            try:
                target = _import(names[name])  # what a short name's arguments bind to
            except ImportError as e:
                return str(e)
        return _binds(target, kw, CONTEXT[part]) or _dry_build(part, value)

    def check(value):
        if not many:
            return one(value)
        if not isinstance(value, (list, tuple)) or len(value) < min_len:
            return f"must be a list of at least {min_len} {part}(s)"
        for i, v in enumerate(value):
            problem = one(v)
            if problem:
                return f"entry {i}: {problem}"
    return check


# what a dry build of a part gets: small made-up sizes (an argument of the wrong kind fails on them too)
_DRY_CONTEXT = {"encoder": dict(obs_dim=3, action_dim=2, hidden=4, embed_dim=2, horizon=3),
                "decoder": dict(obs_dim=3, action_dim=2, hidden=4, embed_dim=2, horizon=3),
                "policy": dict(obs_dim=3, action_dim=2)}


def _dry_build(part: str, value) -> str | None:
    """Build the part once (a detector: and fit it on 40 made-up rows), leaving every global RNG as it was:
    an argument of the wrong type or value fails here, not after hours of training."""
    if part not in _DRY_CONTEXT and part != "detector":
        return None  # user simulators load model files, reward anomalies need a fleet: built with their fleet
    if isinstance(value, (DictConfig, ListConfig)):
        value = OmegaConf.to_container(value, resolve=True)
    try:
        as_json = json.dumps(value, sort_keys=True)
    except TypeError:  # a value of Python objects (not a config's): built every time
        return _dry_built_value(part, value)
    return _dry_built(part, as_json)


@functools.lru_cache(maxsize=256)
def _dry_built(part: str, as_json: str) -> str | None:
    """``_dry_build`` of a config value, once per process: a config is checked again and again (every
    job of a sweep, each ``validate`` of a test), a detector's fit costs ~0.2 s."""
    return _dry_built_value(part, json.loads(as_json))


def _dry_built_value(part: str, value) -> str | None:
    state = np.random.get_state()
    try:
        with torch.random.fork_rng():
            if part == "detector":
                seeded(build(part, value), 0).fit(np.random.default_rng(0).normal(size=(40, 3)))
            else:
                build(part, value, **_DRY_CONTEXT[part])
    except Exception as e:  # whatever the part raises, said in one line
        return f"{'cannot fit' if part == 'detector' else 'cannot build'} it: {' '.join(str(e).split())[:300]}"
    finally:
        np.random.set_state(state)
    return None


def _binds(target, kw: dict, context: tuple[str, ...]) -> str | None:
    try:
        signature = inspect.signature(target)
    except (TypeError, ValueError):  # a builtin without a signature: it will tell at build time
        return None
    try:
        signature.bind_partial(**{k: None for k in kw})
    except TypeError as e:
        accepts = [p for p in signature.parameters if p not in context and p != "self"]
        return f"{e}; it takes {accepts}"
    return None


def part_rules() -> dict:
    """The config rules of the parts both recipes read."""
    return {"policy": rule("policy"), "model.encoder": rule("encoder"), "model.decoder": rule("decoder"),
            "test.detector": rule("detector"), "baselines.detectors": rule("detector", many=True)}


# ---------------------------------------------------------------------------- bodies, defects, fleets
def body(value) -> Body:
    """A shipped body's name, the path of an MJCF file, ``{path: FILE, sensors: [...], reward_sensor: ...}``
    (``components.bodies.mjcf_body``), or a ``Body``."""
    value = _plain(value)
    if isinstance(value, Body):
        return value
    if isinstance(value, Mapping):
        kw = dict(value)
        kw["sensors"] = tuple(kw.get("sensors") or ())
        return bodies.mjcf_body(kw.pop("path"), **kw)
    if isinstance(value, str) and value in BODIES:
        return BODIES[value]
    if isinstance(value, str) and (value.endswith(".xml") or os.path.sep in value):
        return bodies.mjcf_body(value)
    raise ValueError(f"unknown body {value!r} (field 'body'); shipped: {sorted(BODIES)}, or the path of an MJCF "
                     f"file (.xml)")


def body_rule(value) -> str | None:
    """The config rule of ``env.body``: a body ``body`` can build."""
    try:
        body(value)
    except (ValueError, FileNotFoundError, KeyError, TypeError) as e:
        return str(e)


def system_sizes(env) -> tuple[int, int, int]:
    """One system's observation and action sizes and the bytes of its simulation state, for the
    recipes' memory check (``intersad.config.memory_fits``). Users: the shipped simulators' sizes. A
    body that does not build counts as the smallest (it is refused where the fleet is built)."""
    env = _plain(env)
    if env.get("kind") == "users":
        return users.users_env.OBS_DIM, users.users_env.ACTION_DIM, 0
    try:
        the_body = body(env["body"])
        model = fleets.compile_system(the_body, None, env.get("mass", "density"))
    except Exception:
        return 1, 1, 0
    return the_body.obs_dim, the_body.action_dim, mujoco.MjData(model).nbuffer


def defect(value, body_name: str | None = None) -> Defect | None:
    """A shipped defect's name, a list of edits / ``{name, mass, edits}`` (``defect_from_config``), a ``Defect``,
    or None: the body's default (``DEFAULT_DEFECT``; None for a body without one)."""
    value = _plain(value)
    if value is None:
        value = DEFAULT_DEFECT.get(body_name)
    if isinstance(value, str):
        if value not in DEFECTS:
            raise DefectError(f"unknown defect {value!r} (field 'defect'); shipped: {sorted(DEFECTS)}, "
                              f"or a list of edits {{kind, field, names, value|add|scale}}")
        return DEFECTS[value]
    return as_defect(value)


# what make_fleet and FleetEnv take (FleetEnv.__init__: torchrl's metaclass hides the class's own signature)
_FLEET_KEYS = (inspect.signature(fleets.make_fleet).parameters.keys()
               | inspect.signature(fleets.FleetEnv.__init__).parameters.keys())


def make_fleet(env, **kwargs) -> fleets.FleetEnv:
    """``intersad.fleet.make_fleet`` from an ``env`` config section (``body`` and ``defect`` as above; keys
    the fleet does not take, such as ``name`` or ``kind``, are left out), or from a body alone
    (``make_fleet("walker", num_systems=100)``); ``kwargs`` override it."""
    env = _plain(env)
    env = {**(env if isinstance(env, Mapping) else {"body": env}), **kwargs}
    the_body = body(env.pop("body"))
    settings = {k: v for k, v in env.items() if k in _FLEET_KEYS and k not in ("defect", "systems")}
    return fleets.make_fleet(the_body, defect=defect(env.get("defect"), the_body.name), **settings)


def make_proxy(cfg, seed: int, fresh: int = 0, surrogates: bool = True, detectors=None, parts: float | None = None):
    """InterSAD-T's search objective from a recipe config's ``env``, ``proxy`` and ``test.feature``:
    a ``SensitivityProxy`` of the nominal body under the test protocol's physics and noise, seeded
    ``proxy.seed_offset + seed + 1_000_000 * fresh`` (``fresh`` > 0: a validator, drawn apart from
    every seed's search proxy). ``proxy.surrogates`` stand in for those of ``proxy.detectors`` they name;
    ``surrogates=False``: fit ``proxy.detectors`` themselves. ``detectors`` and ``parts`` replace
    ``proxy.detectors`` and ``proxy.parts``."""
    from intersad.sensitivity import KINDS, PerturbationRanges, SensitivityProxy

    p = cfg.proxy
    ranges = PerturbationRanges(**{k: (None if p[k] is None else tuple(p[k])) for k in KINDS})
    protocol = {k: cfg.env[k] for k in ("obs_noise", "control_timestep", "reset", "mass", "horizon", "backend")}
    fitted = named_detectors(p.detectors if detectors is None else detectors)
    stand_ins = {k: build("detector", v) for k, v in p.surrogates.items() if k in fitted} if surrogates else {}
    parts = p.parts if parts is None else parts
    return SensitivityProxy(body(cfg.env.body), ranges=ranges, num_normal=p.num_normal, per_group=p.per_group,
                            draws=p.draws, detectors=fitted, surrogates=stand_ins, parts=parts,
                            part_systems=p.part_systems, part_tail=p.part_tail, feature=cfg.test.feature,
                            seed=p.seed_offset + seed + 1_000_000 * fresh, **protocol)


def make_validators(cfg, seed: int, **kwargs) -> list:
    """The fresh proxies a seed's search re-scores its finalists on: ``proxy.validation`` of them
    (none when ``search.finalists`` is 0), ``make_proxy(cfg, seed, fresh, **kwargs)`` for fresh = 1, 2, ..."""
    count = cfg.proxy.validation if cfg.search.finalists else 0
    return [make_proxy(cfg, seed, fresh, **kwargs) for fresh in range(1, 1 + count)]


def make_readers(cfg, seed: int) -> list:
    """The proxies that choose the detector reading a seed's found probe among ``proxy.readers``
    (``intersad.sensitivity.best_reader``): its search proxy and validators, seeded alike, fitting
    those detectors themselves and without the parts' score (which no detector reads)."""
    kwargs = dict(surrogates=False, detectors=cfg.proxy.readers, parts=0.0)
    return [make_proxy(cfg, seed, **kwargs), *make_validators(cfg, seed, **kwargs)]


def make_systems(env, *, num_systems: int, anomaly_ratio: float, seed: int, strength: float | None = None,
                 num_probe: int | None = None):
    """Any recipe's fleet from its ``env`` section: users who fake clicks on a share ``strength`` of
    their items (``env.kind: users``), bodies whose reward sensor is off by ``strength``
    (``env.reward_anomaly``), or else bodies of which ``anomaly_ratio`` carry ``env.defect``."""
    env = _plain(env)
    if env.get("kind") == "users":
        return build("users", env.get("simulator", env.get("name")), num_users=num_systems, anomaly_ratio=anomaly_ratio,
                     fake_click_ratio=strength, num_probe=num_probe, horizon=env["horizon"], seed=seed,
                     weights_dir=env.get("weights_dir"), obs_noise=env.get("obs_noise", 0.0))
    if env.get("reward_anomaly") is not None:
        sensor = build("reward_anomaly", env["reward_anomaly"], choose_anomalous(num_systems, anomaly_ratio, seed=seed),
                       strength)
        return make_fleet(env, num_systems=num_systems, anomaly_ratio=0.0, num_probe=num_probe, seed=seed,
                          reward_anomaly=sensor)
    return make_fleet(env, num_systems=num_systems, anomaly_ratio=anomaly_ratio, num_probe=num_probe, seed=seed)


def calibration_fleet(config):
    """The normal fleet on which a run makes its label-free test-time choices (``test.gains``):
    ``train.num_systems`` normal systems of its env, seeded by its ``seed``; ``config`` is the run's
    config (a Hydra config, or a checkpoint's as a dict)."""
    config = _plain(config)
    return make_systems(config["env"], num_systems=config["train"]["num_systems"], anomaly_ratio=0.0,
                        strength=config["anomaly"]["strengths"][0], seed=config["seed"])
