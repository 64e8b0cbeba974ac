"""InterSAD-T: learn a probing policy that exposes bodies with anomalous transitions.

    python recipes/intersad_t.py                       # cheetah, the paper's Table II protocol
    python recipes/intersad_t.py body=walker           # any value: key=value (recipes/config/)
    python recipes/intersad_t.py preset=smoke run_dir=/tmp/smoke
    python recipes/intersad_t.py -m env.horizon=5,10 run_dir=runs/h   # a sweep: a run per job, runs/h/0, runs/h/1
    intersad compare runs/h                            # the jobs' tables side by side, and compare.png

Reads top to bottom: config, fleets, models, training of InterSAD-T and its ablations, the
baselines' probing policies, evaluation of every method under one protocol, report. Swap a
component by changing the line that builds it.
"""

import copy
import functools
import os
from importlib import import_module
from xml.etree import ElementTree

import hydra
from omegaconf import DictConfig, ListConfig, OmegaConf

from intersad.config import (
    ConfigError,
    batch_fits_fleet,
    body_files,
    boolean,
    checked_overrides,
    choice,
    deferred,
    enough_test_anomalies,
    integer,
    interval,
    memory_fits,
    number,
    numbers,
    one_line_errors,
    optional,
    recipe_rules,
    schedule_check,
    shown,
    subset,
    sweep_job,
    text,
    validate,
)


def part(name: str, **kwargs):  # a part's rule (components/registry.py): a known name, arguments it takes
    return deferred(lambda: import_module("components.registry").rule(name, **kwargs))


def one_of(module: str, name: str):  # choice(*module.name)
    return deferred(lambda: choice(*getattr(import_module(module), name)))


def surrogates(value):
    """``proxy.surrogates``: ``{detector's short name: the detector the proxy fits in its place}``
    (an entry applies where its detector is in ``proxy.detectors``)."""
    if not isinstance(value, (dict, DictConfig)):
        return "must be a mapping {detector's short name: the detector the proxy fits in its place}"
    for key, detector in value.items():
        registry = import_module("components.registry")
        problem = None if key in registry.DETECTORS else f"unknown detector {key!r}"
        problem = problem or registry.rule("detector")(detector)
        if problem:
            return f"{key}: {problem}"


# What each config key may be; checked before anything is built (intersad/config.py). The rules that read
# the components (torch: seconds) are deferred: checked after every plain key and check passed.
FEATURES = ("response", "state", "trajectory")  # no embedding: InterSAD-T's probe is open loop, without an encoder
PROXY_SELECTED = "InterSAD-T (paper loop, proxy-selected)"
KINDS = ("radius", "density", "gear", "damping")  # intersad.sensitivity.KINDS (tests/test_sweeps.py)
RULES = {
    **recipe_rules(features=FEATURES),
    "env.nthread": optional(integer(min=1)),
    "env.horizon": integer(min=1), "env.tolerance": number(min=0, max=1, open_max=True),
    "test.obs_noise": optional(numbers(min_len=1, min=0)), "test.embedding": boolean,
    "env.obs_noise": number(min=0), "env.control_timestep": optional(number(min=0, open_min=True)),
    "train.anomaly_ratio": number(min=0, max=1, open_max=True),
    "proxy.validation": integer(min=0),
    "proxy.num_normal": integer(min=2), "proxy.per_group": integer(min=1), "proxy.draws": integer(min=1),
    **{f"proxy.{kind}": optional(interval) for kind in KINDS},
    "proxy.seed_offset": integer(min=0), "proxy.parts": number(min=0, max=1), "proxy.part_systems": integer(min=2),
    "proxy.part_tail": number(min=0, max=1, open_min=True),
    "workers": optional(integer(min=1)), "ray.address": optional(text),
    "train.population": boolean, "model.normalize_obs": boolean,
    "baselines.random": boolean, "baselines.paper_loop": boolean, "baselines.ddpg": boolean,
    "baselines.proxy_selected": boolean,
    "diagnosis.enabled": boolean, "diagnosis.num_systems": integer(min=1), "diagnosis.null_systems": integer(min=20),
    "baselines.ddpg_iterations": integer(min=1),
    "baselines.ddpg_updates": integer(min=0), "baselines.ddpg_checkpoint_every": integer(min=1),
    # deferred: the parts (components/registry.py), the body, and names from modules that import torch
    "policy": part("policy"), "model.encoder": part("encoder"), "model.decoder": part("decoder"),
    "test.detector": part("detector"), "baselines.detectors": part("detector", many=True),
    "proxy.detectors": part("detector", many=True), "baselines.ddpg_detector": part("detector"),
    "proxy.readers": deferred(lambda: optional(import_module("components.registry").rule("detector", many=True))),
    "proxy.surrogates": deferred(lambda: surrogates),
    "env.body": deferred(lambda: import_module("components.registry").body_rule),
    "env.mass": one_of("intersad.body_contract", "MASS_MODES"), "env.reset": one_of("intersad.body_contract", "RESETS"),
    "env.backend": one_of("intersad.fleet", "BACKENDS"), "sen.form": one_of("intersad.losses", "SEN_FORMS"),
    "baselines.ablations": deferred(lambda: subset(*import_module("intersad.run").ABLATIONS)),
}


def distinct_test_defects(cfg):
    """Each of ``test.defects`` has a table and files of its own, named by the defect: two of one name are refused."""
    if cfg.test.defects is None:
        return None
    if not isinstance(cfg.test.defects, ListConfig):
        return f"test.defects={cfg.test.defects}: must be a list of defects, or null (env.defect)"
    defects, seen = OmegaConf.to_container(cfg.test.defects), {}
    for i, defect in enumerate(defects):
        name = defect.get("name") if isinstance(defect, dict) else defect if isinstance(defect, str) else None
        key = name if name is not None else repr(defect)  # an unnamed list of edits: its edits
        if key in seen:
            return (f"test.defects={shown(defects)}: entries {seen[key]} and {i} are both "
                    f"{name or 'the same list of edits'}; give each its own name ({{name: ..., edits: [...]}})")
        seen[key] = i


def defect_given(cfg):
    """A body of the user's (an MJCF file) has no shipped defect (a shipped body has its default,
    components/registry.py DEFAULT_DEFECT): where its fleets need one (the test fleets, unless
    test.defects names theirs; the training fleet's anomalies or manufacturing spread) it must be given."""
    body = OmegaConf.to_container(cfg.env, resolve=True)["body"]
    path = body.get("path") if isinstance(body, dict) else body
    if not isinstance(path, str) or not path.endswith(".xml") and os.path.sep not in path or not os.path.isfile(path):
        return None  # a shipped body's name (or a file that is not there: env.body's rule names it)
    defects = OmegaConf.to_container(cfg.test.defects) if isinstance(cfg.test.defects, ListConfig) else None
    needs = ([] if defects is not None else ["its test fleets"]) + (
        ["the training fleet's anomalies (train.anomaly_ratio > 0)"] if cfg.train.anomaly_ratio > 0 else []) + (
        ["its manufacturing spread (env.tolerance > 0)"] if cfg.env.tolerance > 0 else [])
    if cfg.env.defect is None and needs:
        names = [e.get("name") for a in _mjcf(path).iter("actuator") for e in a if e.get("name")]
        return (f"env.defect: must be given for body={os.path.basename(path)} (a body without a shipped defect), "
                f"the one {' and '.join(needs)} carry: env.defect=[{{kind: actuator, field: gear, "
                f"names: [{names[0] if names else 'MOTOR'}], scale: 0.8}}] (a list of edits of geoms, joints, "
                f"actuators; or a shipped defect's name)")
    if defects is not None and None in defects:
        return (f"test.defects={shown(defects)}: entry {defects.index(None)} is null (env.defect's), and "
                f"body={os.path.basename(path)} has no shipped defect: name each")


def _mjcf(path: str) -> ElementTree.Element:  # the file's XML, for the actuators' names a hint gives
    try:
        return ElementTree.parse(path).getroot()
    except (OSError, ElementTree.ParseError):
        return ElementTree.Element("mujoco")


def system_sizes(cfg):  # one system's sizes, for memory_fits
    return import_module("components.registry").system_sizes(cfg.env)


CHECKS = (enough_test_anomalies, batch_fits_fleet, defect_given, distinct_test_defects,
          schedule_check("search", "intersad.probe_search:SearchSchedule", whole=True),
          schedule_check("train", "intersad.training:TrainSchedule", whole=False),
          deferred(lambda: memory_fits(system_sizes)))
CONFIG = dict(config_path="config/intersad_t", config_name="config")
# Keys a resume may change beside every recipe's (intersad.run.RESUME_FREE): the baselines trained
# apart, the test protocol's own, where the search's candidates are scored (not what they score) and
# the fast backend's threads (the same trajectories on any number). `train.population` only changes
# float rounding, and a seed started alone resumes alone; the search's final pick (search.finalists,
# proxy.validation) and its probe's reader (proxy.readers) are recomputed from its checkpointed
# candidates on every run.
RESUME_FREE = ("train.population", "baselines.paper_loop", "baselines.ddpg", "baselines.ddpg_checkpoint_every",
               "baselines.ddpg_detector", "test.defects", "test.obs_noise", "test.embedding", "diagnosis",
               "search.finalists", "proxy.validation", "proxy.readers", "workers", "ray", "env.nthread")


@body_files  # body=path/to/robot.xml
@checked_overrides(**CONFIG, rules=RULES, hints={"body": "or path/to/robot.xml"})
@hydra.main(**CONFIG, version_base=None)
@one_line_errors
def main(cfg: DictConfig) -> None:
    sweep_job(cfg)  # -m: each job's run_dir is its own, <run_dir>/<job number>
    validate(cfg, RULES, CHECKS)

    # Imports after the config is checked: they take seconds (torch, torchrl, mujoco).
    from components import registry
    from intersad.evaluation import evaluate, tables
    from intersad.keys import OBS
    from intersad.run import Run
    from intersad.workers import ScorePool

    run = Run(cfg, kind=cfg.body.name, exp_name=f"intersad_t-{cfg.body.name}", resume_free=RESUME_FREE)

    # Fleets: the training fleet is probed B systems at a time; each test repeat is a new fleet, of each
    # defect and noise the tables are of (a defect the body cannot take is refused here, before training).
    test_defects, test_noises = test_settings(cfg)
    probe_spec = train_fleet(cfg, cfg.seed)
    obs_dim, action_dim = probe_spec.observation_spec[OBS].shape[-1], probe_spec.action_spec.shape[-1]

    # InterSAD-T: the open-loop probe, and the detector reading it, that best reveal perturbed bodies
    # (label-free): the search maximises the sensitivity proxy, nominal bodies and randomly perturbed
    # ones (never a test defect) probed under the test protocol's physics and noise. RS-selected: the
    # best of the search's initial random sequences (both picked among finalists re-scored on fresh
    # proxies, proxy.validation). Every seed's search side by side, their candidates scored by
    # `workers` processes (or on the Ray cluster at ray.address).
    # With proxy.readers, the detector is chosen after the search, for the probe found, on the same proxies.
    proxies = {seed: (registry.make_proxy(cfg, seed), registry.make_validators(cfg, seed)) for seed in run.seeds}
    readers = {seed: reader(cfg, seed) for seed in run.seeds} if cfg.proxy.readers else {}
    with ScorePool(cfg.workers, address=cfg.ray.address) as pool:
        searches = run.searches("InterSAD-T", proxies, horizon=cfg.env.horizon, action_dim=action_dim, pool=pool,
                                readers=readers)

    # Training: every trained method once per training seed; each seed's results are its own, the table
    # pools them. The searched probes and the baselines' policies, then the paper's loop and its ablations.
    methods = searched_methods(cfg, run, searches, proxies, readers, obs_dim, action_dim)
    if cfg.baselines.paper_loop:
        methods += paper_loop(cfg, run, proxies, obs_dim, action_dim)

    # Evaluation: every method on the same test fleets, initial states and noise draws.
    sections = []
    for defect, noise in ((d, n) for d in test_defects for n in test_noises):
        results = evaluate(methods, lambda seed: test_fleet(cfg, seed, defect, noise), repeats=cfg.test.repeats,
                           seed=cfg.test.seed, progress=run.progress)
        tags = {**({"defect": defect} if cfg.test.defects else {}),
                **({"obs_noise": noise} if cfg.test.obs_noise is not None else {})}
        sections.append((tags, results))
    payload = (tables(sections[0][1], methods) if not sections[0][0] else
               {"runs": [{**tags, **tables(results, methods)} for tags, results in sections]})

    # Diagnosis: what is wrong with the systems each seed's InterSAD-T flags, on each defect's first
    # test fleet; the true defect and the labels are read to measure it, never by it.
    if cfg.diagnosis.enabled:
        payload["diagnosis"] = diagnose(cfg, [m for m in methods if m.name == "InterSAD-T"], test_defects,
                                        test_noises)

    # Report: the table per test setting, ROC curves and embeddings, the logger's.
    run.report(sections, payload,
               title=f"InterSAD-T on {cfg.body.name}: ROC-AUC / AP over {cfg.test.repeats} test fleets",
               embed=["InterSAD-T"] + (["RS-iForest"] if cfg.baselines.random else []))
    if cfg.diagnosis.enabled:
        from intersad.diagnosis import table

        print(f"\nDiagnosis of the systems InterSAD-T flags (first test fleet of each defect):\n"
              f"{table(payload['diagnosis']['rows'])}")


# ------------------------------------------------------------------------------ the recipe's parts
def train_fleet(cfg, seed, every=False):
    """A training fleet of normal systems (train.anomaly_ratio), probed train.batch_size at a time (all: ``every``)."""
    from components import registry

    return registry.make_fleet(cfg.env, num_systems=cfg.train.num_systems, anomaly_ratio=cfg.train.anomaly_ratio,
                               num_probe=None if every else cfg.train.batch_size, seed=seed)


def test_fleet(cfg, seed, defect, obs_noise):
    from components import registry

    return registry.make_fleet(cfg.env, defect=defect, obs_noise=obs_noise, num_systems=cfg.test.num_systems,
                               anomaly_ratio=cfg.test.anomaly_ratio, seed=seed)


def test_settings(cfg) -> tuple[list, list]:
    """The test fleets' defects and noises: env.defect and env.obs_noise, or each of test.defects x
    test.obs_noise (one table each, the probes trained once). A defect the body cannot take is refused."""
    from components import registry

    defects = OmegaConf.to_container(cfg.test.defects) if cfg.test.defects else [cfg.env.defect]
    noises = list(cfg.test.obs_noise) if cfg.test.obs_noise is not None else [cfg.env.obs_noise]
    for defect in defects:
        try:
            registry.make_fleet(cfg.env, defect=defect, num_systems=1, anomaly_ratio=0.0)
        except ValueError as e:  # DefectError included
            raise ConfigError(f"{'test.defects' if cfg.test.defects else 'env.defect'}={defect}: {e}") from e
    return defects, noises


def make_policy(cfg, obs_dim, action_dim):  # components/registry.py: the 400-300 MLP, tanh
    from components.registry import build

    return build("policy", cfg.policy, obs_dim=obs_dim, action_dim=action_dim)


def reader(cfg, seed):
    """``probe -> detector name``: the one of proxy.readers that the seed's search proxy and validators
    see read the probe best (``intersad.sensitivity.best_reader``; printed with every candidate's mean)."""
    from components import registry
    from intersad.sensitivity import best_reader

    proxies = functools.cache(lambda: registry.make_readers(cfg, seed))  # built once the probe is found

    def choose(probe, method="InterSAD-T"):
        name, means = best_reader(probe, proxies())
        print(f"{method} seed {seed}: read by {name} (proxy ROC-AUC "
              + ", ".join(f"{k} {v:.3f}" for k, v in means.items()) + ")")
        return name
    return choose


def searched_methods(cfg, run, searches, proxies, readers, obs_dim, action_dim) -> list:
    """Per seed, InterSAD-T's searched probe and RS-selected's, each read by the detector the proxy
    chose for it (``readers[seed]`` where given), and DDPG's trained policy; then the random sequences'
    rows (RS-*)."""
    import torch

    from components import registry
    from components.registry import build
    from intersad.ddpg import train_ddpg
    from intersad.evaluation import Method, random_probing

    feature, proxy_detectors = cfg.test.feature, registry.named_detectors(cfg.proxy.readers or cfg.proxy.detectors)
    methods = []
    for seed in run.seeds:
        torch.manual_seed(seed)  # what is built below draws from this seed's stream, as in a run of it alone
        found, sensitivity = searches[seed], proxies[seed][0]
        methods.append(Method("InterSAD-T", found.probe, proxy_detectors[found.detector], feature, seed=seed))
        if cfg.baselines.random:
            best = (readers[seed](found.rs_selected, "RS-selected") if readers
                    else sensitivity.best_detector(found.rs_selected)[0])
            methods.append(Method("RS-selected", found.rs_selected, proxy_detectors[best], feature, seed=seed))
        if cfg.baselines.ddpg:
            ddpg_actor = train_ddpg(train_fleet(cfg, seed), make_policy(cfg, obs_dim, action_dim),
                                    iterations=cfg.baselines.ddpg_iterations,
                                    updates_per_iteration=cfg.baselines.ddpg_updates, seed=seed,
                                    progress=run.progress, checkpointer=run.checkpointer("DDPG", seed),
                                    checkpoint_every=cfg.baselines.ddpg_checkpoint_every, logger=run.logger,
                                    name=f"DDPG/seed{seed}")
            methods.append(Method(f"DDPG-{registry.label(cfg.baselines.ddpg_detector)}", ddpg_actor,
                                  build("detector", cfg.baselines.ddpg_detector), feature, seed=seed))
    if cfg.baselines.random:
        random_detectors = registry.named_detectors(cfg.baselines.detectors, name=registry.label)
        methods += random_probing("RS", cfg.env.horizon, action_dim, feature, random_detectors)
    return methods


def paper_loop(cfg, run, proxies, obs_dim, action_dim) -> list:
    """The paper's loop and its ablations: SEN moves a policy, reconstruction trains the encoder-decoder.
    With train.population a variant's seeds train together, one batch (intersad/population.py). Policy
    selection probes every training system at once (normal systems only, no labels); it re-seeds its
    fleet on every call, so one fleet per seed serves every variant."""
    import torch

    from components.registry import build
    from intersad.evaluation import Method, response_spread
    from intersad.losses import ReconstructionLoss, SENLoss
    from intersad.replay import make_trajectory_buffer
    from intersad.run import variants

    detector, feature = build("detector", cfg.test.detector), cfg.test.feature
    sizes = dict(obs_dim=obs_dim, action_dim=action_dim, hidden=cfg.model.hidden, embed_dim=cfg.model.embed_dim,
                 horizon=cfg.env.horizon)
    select_fleets = {seed: train_fleet(cfg, seed, every=True) for seed in run.seeds}
    methods = []
    for variant in variants("InterSAD-T", cfg.baselines.ablations, full_name="InterSAD-T (paper loop)"):
        members = {}
        for seed, select_fleet in select_fleets.items():
            torch.manual_seed(seed)  # the same networks whether the seed trains alone or in a population
            pi, enc = make_policy(cfg, obs_dim, action_dim), build("encoder", cfg.model.encoder, **sizes)
            dec = build("decoder", cfg.model.decoder, **sizes)
            # the full loop's snapshots are also chosen by the search's proxy (a row of its own): the
            # policy that best reveals perturbed bodies, where the spread keeps the one that neutralises most
            by_proxy = cfg.baselines.proxy_selected and variant.sen and variant.erm
            proxy_pi = copy.deepcopy(pi) if by_proxy else None
            members[seed] = dict(
                env=train_fleet(cfg, seed),
                policy=pi,
                model_loss=ReconstructionLoss(enc, dec),
                sen_loss=SENLoss(pi, enc, form=cfg.sen.form),
                buffer=make_trajectory_buffer(cfg.replay.capacity, scratch_dir=run.replay_storage(variant, seed),
                                              batch_size=cfg.train.batch_size, seed=seed),
                on_first_batch=enc.fit_normalizer if cfg.model.normalize_obs else None,
                # keep the policy under which the (normal) training systems respond most alike
                select={"spread": lambda p, e=enc, f=select_fleet: response_spread(f, p, scale=e.normalizer.scale),
                        **({"proxy": lambda p, proxy=proxies[seed][0]: -proxy(p)} if by_proxy else {})},
                selected={"proxy": proxy_pi} if by_proxy else None,
            )
            methods.append(Method(variant.name, pi, detector, feature, encoder=enc, seed=seed))
            if by_proxy:
                methods.append(Method(PROXY_SELECTED, proxy_pi, detector, feature, seed=seed))
            if cfg.test.embedding:  # its encoder's embedding scored too, as the paper's RQ4 compares
                methods.append(Method(f"{variant.name} [embedding]", pi, detector, "embedding", encoder=enc,
                                      seed=seed, supplementary=True))
        if cfg.train.population:
            run.train_population(variant, members)
        else:
            for seed, kw in members.items():
                run.train(variant, seed=seed, **kw)
    return methods


def diagnose(cfg, probes, defects, noises) -> dict:
    """intersad/diagnosis.py's measure of each probe on each test defect's first fleet: rows and a summary."""
    from components import registry
    from intersad.diagnosis import Diagnosis, measure, summary, true_cause

    nominal, rows = registry.body(cfg.env.body), []
    settings = {k: cfg.env[k] for k in ("control_timestep", "reset", "mass", "horizon", "backend")}
    for m, noise in ((m, n) for m in probes for n in noises):
        diagnosis = Diagnosis(nominal, m.probe, feature=m.feature, obs_noise=noise, seed=m.seed,
                              num_systems=cfg.diagnosis.num_systems, null_systems=cfg.diagnosis.null_systems,
                              **settings)
        for value in defects:
            defect = registry.defect(value, cfg.body.name)
            single = len(defect.edits) == 1 and (len(defect.edits[0].names) == 1
                                                   or defect.name in registry.DEFECT_SETS["single_part"])
            try:
                truth = true_cause(nominal, defect)
            except ValueError:  # an edit of no diagnosis kind: diagnosed, not measured
                truth = None
            row = measure(diagnosis, m, test_fleet(cfg, cfg.test.seed, value, noise), truth, single,
                          seed=cfg.test.seed)
            del row["seconds"]  # wall time: a resumed run's results.json is an uninterrupted one's
            rows.append({"defect": defect.name, "seed": m.seed, **({"obs_noise": noise} if len(noises) > 1 else {}),
                         **row})
    return {"rows": rows, "summary": summary(rows)}


if __name__ == "__main__":
    main()
