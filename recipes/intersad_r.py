"""InterSAD-R: learn a probing policy that exposes systems with anomalous rewards.

    python recipes/intersad_r.py                                   # built-in synthetic users
    python recipes/intersad_r.py env=virtualtaobao env.weights_dir=DIR      # DIR: VirtualTaobao's model files
    python recipes/intersad_r.py env=cheetah_reward                # robots with a miscalibrated reward sensor
    python recipes/intersad_r.py preset=smoke run_dir=/tmp/smoke
    python recipes/intersad_r.py -m sen.form=relative,variance run_dir=runs/f   # a run per job: runs/f/0, runs/f/1

Reads top to bottom: config, fleets, models, training of InterSAD-R and its ablation (and the
label-free choice among a seed's ``train.candidates``), on robot fleets the searched probe
(InterSAD-R (search)), evaluation of every method for each anomaly strength (fake-click ratio a,
or a reward sensor's scale or bias), report. It shares every loop
with ``intersad_t.py``; the two differ in their components.
"""

import functools
from importlib import import_module

import hydra
from omegaconf import DictConfig, OmegaConf

from intersad.config import (
    TESTED_PROBE_RULES,
    ConfigError,
    batch_fits_fleet,
    boolean,
    checked_overrides,
    choice,
    deferred,
    enough_test_anomalies,
    integer,
    memory_fits,
    number,
    numbers,
    one_line_errors,
    recipe_rules,
    schedule_check,
    subset,
    sweep_job,
    validate,
)


def part(name: str, **kwargs):  # a part's rule (components/registry.py): a known name, arguments it takes
    return deferred(lambda: import_module("components.registry").rule(name, **kwargs))


def one_of(module: str, name: str):  # choice(*module.name)
    return deferred(lambda: choice(*getattr(import_module(module), name)))


# What each config key may be; checked before anything is built (intersad/config.py). The rules that read
# the components (torch: seconds) are deferred: checked after every plain key and check passed.
RULES = {
    **recipe_rules(features=one_of("intersad.features", "FEATURE_KINDS")),
    "env.kind": choice("users", "fleet"), "env.horizon": integer(min=1), "env.obs_noise": number(min=0),
    "train.explore_std": number(min=0), "train.candidates": integer(min=1), "anomaly.strengths": numbers(min_len=1),
    "model.reward_hidden": integer(min=1), "sen.target": choice("reward", "embedding"),
    "sen.relative_eps": number(min=0, open_min=True), "sen.relative_floor": number(min=0),
    **TESTED_PROBE_RULES,
    "baselines.random": boolean, "baselines.rra": boolean, "baselines.rra_rounds": integer(min=1),
    "baselines.ablations": subset("sen"), "baselines.search": boolean,
    # deferred: the parts (components/registry.py), and names from modules that import torch
    "policy": part("policy"), "model.encoder": part("encoder"), "model.decoder": part("decoder"),
    "test.detector": part("detector"), "baselines.detectors": part("detector", many=True),
    "sen.form": one_of("intersad.losses", "SEN_FORMS"),
}


def env_part_known(cfg):  # the part the env kind reads: its user simulator, or its reward anomaly
    key, part = ("env.simulator", "users") if cfg.env.kind == "users" else ("env.reward_anomaly", "reward_anomaly")
    problem = import_module("components.registry").rule(part)(OmegaConf.select(cfg, key))
    if problem:
        return f"{key}={OmegaConf.select(cfg, key)}: {problem}"


env_part_known.deferred = True  # reads the registry: checked after the plain rules


def system_sizes(cfg):  # one system's sizes, for memory_fits
    return import_module("components.registry").system_sizes(cfg.env)


CHECKS = (enough_test_anomalies, batch_fits_fleet, env_part_known,
          schedule_check("search", "intersad.probe_search:SearchSchedule", whole=True),
          schedule_check("train", "intersad.training:TrainSchedule", whole=False),
          deferred(lambda: memory_fits(system_sizes)))
CONFIG = dict(config_path="config/intersad_r", config_name="config")
# Keys a resume may change beside every recipe's (intersad.run.RESUME_FREE): the baselines trained
# apart; a candidate trains the same whatever `train.candidates` is, the choice among them made
# again on every run; and the blank pages and the gain are the tested probe's, not the trained one's.
RESUME_FREE = ("train.candidates", "baselines.rra", "baselines.rra_rounds", "baselines.search", "test.blank_every",
               "test.gains")


@checked_overrides(**CONFIG, rules=RULES)
@hydra.main(**CONFIG, version_base=None)
@one_line_errors
def main(cfg: DictConfig) -> None:
    sweep_job(cfg)  # -m: each job's run_dir is its own, <run_dir>/<job number>
    validate(cfg, RULES, CHECKS)

    # Imports after the config is checked: they take seconds (torch, torchrl, mujoco).
    from intersad.evaluation import evaluate, tables
    from intersad.run import Run
    from intersad.signal_to_noise import SignalToNoise

    run = Run(cfg, kind=cfg.env.name, exp_name=f"intersad_r-{cfg.env.name}", resume_free=RESUME_FREE)

    # Fleets: users who fake clicks (a = share of faked items), or robots with a miscalibrated reward sensor.
    try:  # the first fleet built: a missing model file is named before anything trains
        probe_spec = train_fleet(cfg, cfg.seed)
    except FileNotFoundError as e:
        raise ConfigError(f"env.weights_dir={cfg.env.get('weights_dir')}: {e}") from e
    action_dim = probe_spec.action_spec.shape[-1]

    # How revealing a probe is of a miscalibrated reward, label-free: the reward's signal-to-noise
    # over the whole normal training fleet (intersad/signal_to_noise.py); one normal fleet per seed,
    # probed all at once, shared by the selection of every variant and the search.
    @functools.cache
    def signal_to_noise(seed):
        normal = systems(cfg, cfg.train.num_systems, 0.0, cfg.anomaly.strengths[0], seed)
        return SignalToNoise(normal, feature=cfg.test.feature, seed=seed)

    # Training: InterSAD-R and its ablation, each seed's train.candidates, the one whose reward stands
    # out most kept (label-free); then the baselines' probes.
    methods, kept, gains = trained_methods(cfg, run, probe_spec, signal_to_noise)
    if gains:  # each probe's steadiness against its gain, the one kept ringed
        from intersad.report import plot_gains

        plot_gains(gains, list(cfg.test.gains), run.dir / "gains.png", f"InterSAD-R on {cfg.env.name}")
    methods += baseline_methods(cfg, run, action_dim, signal_to_noise)

    # Evaluation: one table per anomaly strength, every method on the same test fleets.
    sections, runs = [], []
    for strength in cfg.anomaly.strengths:
        results = evaluate(methods, lambda seed: systems(cfg, cfg.test.num_systems, cfg.test.anomaly_ratio, strength,
                                                         seed),
                           repeats=cfg.test.repeats, seed=cfg.test.seed, progress=run.progress)
        sections.append(({cfg.anomaly.name: strength}, results))
        runs.append({cfg.anomaly.name: strength, **tables(results, methods)})

    # Report: the table per strength, ROC curves and embeddings, the logger's.
    choices = {**({"candidates": kept} if kept else {}), **({"gains": gains} if gains else {})}
    run.report(sections, {"runs": runs, **choices}, embed=["InterSAD-R"],
               title=f"InterSAD-R on {cfg.env.name}: ROC-AUC / AP over {cfg.test.repeats} test fleets")


# ------------------------------------------------------------------------------ the recipe's parts
def systems(cfg, num, anomaly_ratio, strength, seed, num_probe=None):
    from components import registry

    return registry.make_systems(cfg.env, num_systems=num, anomaly_ratio=anomaly_ratio, strength=strength,
                                 seed=seed, num_probe=num_probe)


def train_fleet(cfg, seed):  # normal systems only: training never sees an anomaly
    return systems(cfg, cfg.train.num_systems, 0.0, cfg.anomaly.strengths[0], seed, num_probe=cfg.train.batch_size)


def models(cfg, probe_spec):
    """Policy, encoder (reads (s, a)), decoder (predicts the reward sequence), SEN loss, and what probes
    the training fleet (the policy, plus Gaussian exploration noise if asked: off at test)."""
    from tensordict.nn import TensorDictSequential
    from torchrl.modules import AdditiveGaussianModule

    from components.registry import build
    from intersad import keys
    from intersad.losses import SENLoss

    obs_dim, action_dim = probe_spec.observation_spec[keys.OBS].shape[-1], probe_spec.action_spec.shape[-1]
    sizes = dict(obs_dim=obs_dim, action_dim=action_dim, embed_dim=cfg.model.embed_dim, horizon=cfg.env.horizon)
    pi = build("policy", cfg.policy, obs_dim=obs_dim, action_dim=action_dim)
    enc = build("encoder", cfg.model.encoder, hidden=cfg.model.hidden, **sizes)
    dec = build("decoder", cfg.model.decoder, target="reward", hidden=cfg.model.reward_hidden, **sizes)
    if cfg.sen.target == "embedding":
        sen = SENLoss(pi, enc, form=cfg.sen.form, relative_eps=cfg.sen.relative_eps,
                      relative_floor=cfg.sen.relative_floor)
    else:  # reward
        sen = SENLoss(pi, TensorDictSequential(enc, dec), form=cfg.sen.form, embedding_key=keys.REWARD_PRED,
                      relative_eps=cfg.sen.relative_eps, relative_floor=cfg.sen.relative_floor)
    collect = pi
    if cfg.train.explore_std > 0:
        collect = TensorDictSequential(pi, AdditiveGaussianModule(
            probe_spec.action_spec[0], sigma_init=1.0, sigma_end=1.0, std=cfg.train.explore_std, safe=True))
    return pi, enc, dec, sen, collect


def trained_methods(cfg, run, probe_spec, signal_to_noise) -> tuple[list, list, list]:
    """InterSAD-R and its ablation, each trained train.candidates times per seed (candidate c from torch
    seed candidate_seed(seed, c); candidate 0: the seed itself); the candidate whose reward stands out
    most is kept, label-free, and tested at the gain of test.gains under which normal users answer it
    most steadily. Returns the methods and, where there was a choice, what was kept and each gain."""
    import torch

    from components.registry import build, calibration_fleet
    from intersad.evaluation import Method
    from intersad.losses import RewardPredictionLoss
    from intersad.replay import make_trajectory_buffer
    from intersad.run import candidate_seed, variants
    from intersad.steadiness import tested_probe

    methods, kept, gains = [], [], []
    calibration = functools.cache(lambda: calibration_fleet(cfg))  # built once, and only for several gains
    for seed in run.seeds:
        trained = {}
        for candidate in range(cfg.train.candidates):
            torch.manual_seed(candidate_seed(seed, candidate))  # the models below: as a run of that seed alone
            for variant in variants("InterSAD-R", cfg.baselines.ablations):
                pi, enc, dec, sen, collect = models(cfg, probe_spec)
                run.train(
                    variant,
                    seed=seed,
                    candidate=candidate,
                    env=train_fleet(cfg, seed),
                    policy=collect,
                    model_loss=RewardPredictionLoss(enc, dec),
                    sen_loss=sen,
                    buffer=make_trajectory_buffer(cfg.replay.capacity, batch_size=cfg.train.batch_size,
                                                  scratch_dir=run.replay_storage(variant, seed, candidate)),
                    # label-free policy selection (train.select_every): the policy whose reward stands out most
                    select=(lambda p, snr=signal_to_noise(seed): -snr(p)) if cfg.train.select_every else None,
                )
                trained.setdefault(variant.name, []).append(pi)
        for name, candidates in trained.items():
            pi = candidates[0]
            if len(candidates) > 1:
                scores = [signal_to_noise(seed)(c) for c in candidates]
                best = max(range(len(scores)), key=scores.__getitem__)
                pi = candidates[best]
                kept.append({"method": name, "seed": seed, "signal_to_noise": scores, "kept": best})
                print(f"{name}, seed {seed}: candidates' signal-to-noise {[f'{x:.4g}' for x in scores]}; "
                      f"kept candidate {best}")
            tested, gain, steadiness = tested_probe(pi, cfg.test.blank_every, cfg.test.gains, calibration, cfg.seed)
            if steadiness is not None:
                gains.append({"method": name, "seed": seed, "gain": gain, "steadiness": steadiness})
                print(f"{name}, seed {seed}: tested at gain {gain:g} (test.gains): {max(steadiness):.1%} of the "
                      f"normal users' probed pages at the user's own usual count, and >= 1")
            methods.append(Method(name, tested, build("detector", cfg.test.detector), cfg.test.feature, seed=seed))
    return methods, kept, gains


def baseline_methods(cfg, run, action_dim, signal_to_noise) -> list:
    """InterSAD-R (search), on robot fleets: the open-loop probe of the best signal-to-noise, found by
    InterSAD-T's search (an open-loop probe cannot read a user's profile: see the README); random
    probing (RR-*, detectors on the reward sequence) and RRA."""
    from components import registry
    from components.registry import build
    from components.rra import RRA, env_pull
    from intersad.evaluation import Method, random_probing

    methods, T = [], cfg.env.horizon
    if cfg.baselines.search:
        for seed in run.seeds:  # the search draws from a generator of its own, seeded by the seed
            found = run.search("InterSAD-R (search)", seed=seed, horizon=T, action_dim=action_dim,
                               objective=signal_to_noise(seed))
            methods.append(Method("InterSAD-R (search)", found.probe, build("detector", cfg.test.detector),
                                  cfg.test.feature, seed=seed))
    if cfg.baselines.random:
        methods += random_probing("RR", T, action_dim, "reward",
                                  registry.named_detectors(cfg.baselines.detectors, name=registry.label))
    if cfg.baselines.rra:
        rounds = cfg.baselines.rra_rounds
        methods.append(Method("RRA", None, scorer=lambda fleet, seed: RRA(max_rounds=rounds).fit(
            env_pull(fleet, seed=seed), fleet.num_systems).decision_scores_))
    return methods


if __name__ == "__main__":
    main()
