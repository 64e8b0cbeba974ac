"""Population training: K seeds in one loop train as each would alone, and resume exactly."""

import os

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from components import registry
from components.encoders import make_decoder, make_encoder
from components.policies import make_policy
from components.registry import ENCODERS
from intersad import keys
from intersad.checkpoint import Checkpointer
from intersad.losses import ReconstructionLoss, SENLoss
from intersad.population import PopulationFleet
from intersad.replay import make_trajectory_buffer
from intersad.stacking import StackedModules, member_linear
from intersad.training import Member, TrainSchedule, train, train_population

SCHEDULE = dict(iterations=8, warmup=3, select_every=2, checkpoint_every=0, log_every=1)


class _Interrupt(Exception):
    pass


def _member(seed, directory=None, encoder="lstm", stop_at=None, **fleet):
    """A small cheetah member of seed ``seed``; with ``stop_at`` its selection raises at that iteration."""
    env = registry.make_fleet("cheetah", **{"num_systems": 10, "anomaly_ratio": 0.0, "num_probe": 4, "horizon": 4,
                                   "obs_noise": 0.02, "seed": seed, **fleet})
    torch.manual_seed(seed)
    obs_dim, act_dim = env.observation_spec[keys.OBS].shape[-1], env.action_spec.shape[-1]
    policy = make_policy(obs_dim, act_dim, hidden=(16, 16))
    enc = make_encoder(ENCODERS[encoder], obs_dim, act_dim, hidden=8, embed_dim=4, horizon=4)
    dec = make_decoder(ENCODERS[encoder], obs_dim, act_dim, hidden=8, embed_dim=4, horizon=4)
    storage = None if directory is None else directory / "replay" / f"seed{seed}" / "storage"
    calls = iter(range(3, 100, 2))

    def select(p):  # label-free and deterministic: prefers small action weights
        if next(calls) == stop_at:
            raise _Interrupt
        return sum(w.pow(2).sum() for w in p.parameters()).item()

    return Member(env=env, policy=policy, model_loss=ReconstructionLoss(enc, dec), sen_loss=SENLoss(policy, enc),
                  buffer=make_trajectory_buffer(100, scratch_dir=storage, batch_size=4, seed=seed),
                  checkpointer=None if directory is None else Checkpointer(directory / f"seed{seed}", body="cheetah"),
                  name=f"seed{seed}", on_first_batch=enc.fit_normalizer, select=select)


def _weights(member):
    return [p.detach().clone() for p in list(member.policy.parameters()) + list(member.model_loss.parameters())]


class _Log:
    def __init__(self):
        self.rows = []

    def log_scalar(self, key, value, step):
        self.rows.append((key, value, step))


@pytest.mark.parametrize("encoder", ["lstm", "gru", "mlp"])
def test_a_population_member_trains_as_it_would_alone(encoder):
    seeds = (0, 1, 2)
    population, log = [_member(s, encoder=encoder) for s in seeds], _Log()
    together = train_population(population, schedule=TrainSchedule(**SCHEDULE), logger=log, progress=False)
    for seed, member, metrics in zip(seeds, population, together):
        alone = _member(seed, encoder=encoder)
        alone_metrics = train(env=alone.env, policy=alone.policy, model_loss=alone.model_loss,
                              sen_loss=alone.sen_loss, buffer=alone.buffer, schedule=TrainSchedule(**SCHEDULE),
                              name=alone.name, on_first_batch=alone.on_first_batch, select=alone.select,
                              progress=False)
        assert metrics.keys() == alone_metrics.keys() and f"seed{seed}/selected_iteration" in metrics
        for key, value in alone_metrics.items():
            assert metrics[key] == pytest.approx(value, rel=1e-4, abs=1e-6), key
        for a, b in zip(_weights(member), _weights(alone)):
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
        assert len(member.buffer) == len(alone.buffer) == 8 * 4
    # independent seeds: every member ends elsewhere, and each logs under its own name
    first, second = _weights(population[0]), _weights(population[1])
    assert not all(torch.allclose(a, b) for a, b in zip(first, second))
    assert {key.split("/")[0] for key, _, _ in log.rows} == {"seed0", "seed1", "seed2"}


def test_population_fleet_members_draw_exactly_what_they_draw_alone():
    """Slots, initial states and noise come from each member's seeds; one shared batch steps the physics."""
    kw = dict(num_systems=10, num_probe=4, horizon=3, obs_noise=0.05, anomaly_ratio=0.3)
    seeds = (5, 6, 7)  # the defective systems sit elsewhere in each member's fleet
    fleet = PopulationFleet([registry.make_fleet("cheetah", **kw, seed=s) for s in seeds])
    alone = [registry.make_fleet("cheetah", **kw, seed=s) for s in seeds]
    assert not torch.equal(alone[1].labels, alone[2].labels)
    assert fleet.batch_size == (3, 4) and fleet.action_spec.shape == (3, 4, 6)
    actions = torch.rand(7, 3, 4, 6, generator=torch.Generator().manual_seed(0)) * 2 - 1
    out, outs = fleet.reset(), [f.reset() for f in alone]
    for a in actions:  # through two resets: the members' slot draws and initial states continue
        for k in range(3):
            assert (out[k] == outs[k]).all()
        if out[keys.DONE].all():
            out, outs = fleet.reset(), [f.reset() for f in alone]
            continue
        out = fleet.step(out.set(keys.ACTION, a))[keys.NEXT]
        outs = [f.step(o.set(keys.ACTION, a[k]))[keys.NEXT] for k, (f, o) in enumerate(zip(alone, outs))]
    for k in range(3):  # a member's physics is its window on the shared batch
        assert (fleet.members[k].physics_state() == alone[k].physics_state()).all()
    one, solo = PopulationFleet([registry.make_fleet("cheetah", **kw, seed=9)]), registry.make_fleet("cheetah", **kw,
                                                                                                     seed=9)
    assert one.batch_size == (1, 4) and (one.reset()[0] == solo.reset()).all()
    bad = torch.zeros(3, 4, 6)
    bad[1, 2, 0] = float("nan")
    with pytest.raises(ValueError, match="non-finite action for systems"):
        fleet.step(fleet.reset().set(keys.ACTION, bad))
    with pytest.raises(RuntimeError, match="stepped by its population"):
        fleet.members[0].step(out[0].set(keys.ACTION, torch.zeros(4, 6)))


def test_a_member_reset_on_its_own_restarts_its_own_systems_in_its_window():
    kw = dict(num_systems=4, num_probe=4, horizon=3, obs_noise=0.0)
    # member 2's systems differ from member 1's (all normal), so a member reaching for another's shows
    fleet = PopulationFleet([registry.make_fleet("cheetah", **kw, anomaly_ratio=r, seed=s)
                             for r, s in ((0.0, 1), (0.0, 2), (0.5, 3))])
    alone = registry.make_fleet("cheetah", **kw, anomaly_ratio=0.5, seed=3)
    out, _ = fleet.reset(), alone.reset()
    solo = alone.reset()
    assert (fleet.members[2].reset() == solo).all()  # its second reset, as alone's
    actions = torch.ones(3, 4, 6)
    moved = fleet.step(out.set(keys.ACTION, actions))[keys.NEXT]
    assert torch.equal(moved[keys.OBS][2], alone.step(solo.set(keys.ACTION, actions[2]))[keys.NEXT][keys.OBS])


def test_a_partial_reset_restarts_only_the_members_and_slots_it_names():
    kw = dict(num_systems=6, num_probe=3, horizon=5, obs_noise=0.05, anomaly_ratio=0.0)
    fleet = PopulationFleet([registry.make_fleet("cheetah", **kw, seed=s) for s in (1, 2)])
    alone = registry.make_fleet("cheetah", **kw, seed=2)
    out, solo = fleet.reset(), alone.reset()
    out = fleet.step(out.set(keys.ACTION, torch.ones(2, 3, 6)))[keys.NEXT]
    solo = alone.step(solo.set(keys.ACTION, torch.ones(3, 6)))[keys.NEXT]
    mask = torch.zeros(2, 3, 1, dtype=torch.bool)
    mask[1, 0] = True
    # torchrl keeps the entries not reset from the input (what a collector's carrier holds)
    again = fleet.reset(out.clone().set("_reset", mask))
    assert (again[1] == alone.reset(solo.clone().set("_reset", mask[1]))).all()  # the member's own draws
    assert again[keys.STEP_COUNT].squeeze(-1).tolist() == [[1, 1, 1], [0, 1, 1]]  # member 1's slot 0 restarted
    assert fleet.members[0]._steps.tolist() == [1, 1, 1] and fleet.members[1]._steps.tolist() == [0, 1, 1]
    assert not torch.equal(again[keys.OBS][1, 0], out[keys.OBS][1, 0])
    assert torch.equal(again[keys.OBS][1, 1:], out[keys.OBS][1, 1:])
    assert torch.equal(again[keys.OBS][0], out[keys.OBS][0])
    nothing = fleet.reset(again.clone().set("_reset", torch.zeros(2, 3, 1, dtype=torch.bool)))
    assert fleet.members[1]._steps.tolist() == [0, 1, 1] and torch.equal(nothing[keys.OBS], again[keys.OBS])
    with pytest.raises(ValueError, match="seeded by its members"):
        fleet.set_seed(3)


def test_population_fleet_refuses_members_that_cannot_share_a_batch():
    with pytest.raises(ValueError, match="at least one member"):
        PopulationFleet([])
    with pytest.raises(ValueError, match="horizon"):
        PopulationFleet([registry.make_fleet("cheetah", num_systems=4, horizon=3),
                         registry.make_fleet("cheetah", num_systems=4)])
    with pytest.raises(ValueError, match="body"):
        PopulationFleet([registry.make_fleet("cheetah", num_systems=4), registry.make_fleet("walker", num_systems=4)])
    with pytest.raises(ValueError, match="backend=reference"):
        PopulationFleet([registry.make_fleet("cheetah", num_systems=2), registry.make_fleet("cheetah", num_systems=2,
                                                                         backend="reference")])


def test_an_interrupted_population_resumes_to_the_uninterrupted_weights(tmp_path):
    schedule = TrainSchedule(**{**SCHEDULE, "checkpoint_every": 4})

    def run(directory, stop_at=None):
        members = [_member(s, directory, stop_at=stop_at) for s in (0, 1)]
        population = Checkpointer(directory / "population", body="cheetah")
        try:
            train_population(members, schedule=schedule, checkpointer=population, progress=False)
        except _Interrupt:
            return None
        return members

    straight = run(tmp_path / "a")
    assert run(tmp_path / "b", stop_at=7) is None  # dies after the checkpoint of iteration 4
    assert Checkpointer(tmp_path / "b" / "population", body="cheetah").load()["iteration"] == 4
    resumed = run(tmp_path / "b")
    for a, b in zip(straight, resumed):
        for x, y in zip(_weights(a), _weights(b)):
            assert torch.equal(x, y)
    # the members' own checkpoints are what training each alone writes; the population's is gone
    assert not (tmp_path / "b" / "population" / "checkpoint.pt").exists()
    for seed, member in zip((0, 1), resumed):
        saved = Checkpointer(tmp_path / "b" / f"seed{seed}", body="cheetah").load()
        assert saved["done"] and saved["iteration"] == 8 and saved["replay"]["len"] == 32
        for value, kept in zip(saved["state_dicts"]["policy"].values(), member.policy.state_dict().values()):
            assert torch.equal(value, kept)
        assert set(saved["optimizers"]) == {"model", "policy"}
        state = saved["optimizers"]["policy"]["state"][0]["exp_avg"]
        assert state.shape == next(member.policy.parameters()).shape  # the member's own slice


def test_stacked_modules_clip_each_member_as_torch_clips_it_alone():
    nets = [torch.nn.Linear(3, 2) for _ in range(3)]
    stack = StackedModules([{"net": n} for n in nets])
    params = stack.parameters("net")
    for p, scale in zip(params, (1.0, 5.0)):
        p.grad = torch.randn(p.shape, generator=torch.Generator().manual_seed(1)) * scale
    for k, net in enumerate(nets):
        for p, stacked in zip(net.parameters(), params):
            p.grad = stacked.grad[k].clone()
    stack.clip_grad_norm_(params, 0.5)
    for k, net in enumerate(nets):
        torch.nn.utils.clip_grad_norm_(list(net.parameters()), 0.5)
        for p, stacked in zip(net.parameters(), params):
            torch.testing.assert_close(stacked.grad[k], p.grad)


@pytest.mark.parametrize("batched", [True, False], ids=["member-batched", "vmap"])
@pytest.mark.parametrize("encoder", ["lstm", "gru"])
def test_recurrent_models_of_a_population_equal_torchs_own_kernel(encoder, batched):
    encs = [make_encoder(ENCODERS[encoder], 5, 2, hidden=6, embed_dim=3) for _ in range(3)]
    for e in encs:
        e.normalizer.fit(torch.randn(20, 5) * 3 + 1)  # members' own normalisers, stacked too
    stack = StackedModules([{"enc": e} for e in encs])
    assert stack.batched["enc"]
    stack.batched["enc"] = batched  # the vmap path is what any other model takes
    td = TensorDict({keys.OBS: torch.randn(3, 4, 7, 5), keys.ACTION: torch.rand(3, 4, 7, 2)}, [3, 4, 7])
    out = stack.call("enc", td)[keys.EMBEDDING]
    out.pow(2).sum().backward()
    for k, e in enumerate(encs):
        alone = e(td[k].clone())[keys.EMBEDDING]
        torch.testing.assert_close(out[k], alone)
        alone.pow(2).sum().backward()
        for p, stacked in zip(e.parameters(), stack.parameters("enc")):
            torch.testing.assert_close(stacked.grad[k], p.grad)


def test_the_shipped_models_run_member_batched_and_any_other_under_vmap():
    for encoder, batched in (("lstm", True), ("gru", True), ("mlp", True), ("transformer", False)):
        members = [_member(s, encoder=encoder) for s in (0, 1)]
        stack = StackedModules([{**m.modules, "sen_loss": m.sen_loss} for m in members])
        assert stack.batched == {"policy": True, "model_loss": batched, "sen_loss": batched}, encoder
    # a layer the population does not know (LayerNorm): vmap, each member still its own
    nets = [TensorDictModule(torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.LayerNorm(4)), ["x"], ["y"])
            for _ in range(2)]
    for n in nets:
        torch.nn.init.normal_(n.module[1].weight)
    stack = StackedModules([{"net": n} for n in nets])
    assert not stack.batched["net"]
    td = TensorDict({"x": torch.randn(2, 5, 3)}, [2, 5])
    out = stack.call("net", td)["y"]
    for k, n in enumerate(nets):
        torch.testing.assert_close(out[k], n(td[k].clone())["y"])



@pytest.mark.parametrize("clamp", [False, True])
def test_a_populations_tanh_head_maps_as_torchrls_own_does(clamp):
    from torchrl.modules import TanhModule

    heads = [TanhModule(in_keys=["x"], out_keys=["y"], low=-torch.rand(2) - 0.5, high=torch.rand(2) + 0.5, clamp=clamp)
             for _ in range(3)]
    stack = StackedModules([{"head": h} for h in heads])
    x = torch.randn(3, 4, 5, 2) * 3
    x[:, 0] *= 100  # saturated: tanh is +-1 there, where the clamp (if any) acts
    td = TensorDict({"x": x}, [3, 4, 5])
    for batched in (True, False):  # stacked bounds, and under vmap (bounds that look unstacked)
        stack.batched["head"] = batched
        out = stack.call("head", td.clone())["y"]
        for k, h in enumerate(heads):  # the same ops: the same floats
            torch.testing.assert_close(out[k], h(td[k].clone())["y"], rtol=0, atol=0)


def test_an_rnn_runs_member_batched_only_under_a_parent_that_steps_it():
    class Mine(torch.nn.Module):  # declares nothing: the population cannot know how it runs its LSTM
        def __init__(self):
            super().__init__()
            self.rnn = torch.nn.LSTM(3, 3, batch_first=True)

        def forward(self, x):
            return self.rnn(x)[0]

    for net in (Mine, lambda: torch.nn.Sequential(torch.nn.LSTM(3, 3, batch_first=True))):
        stack = StackedModules([{"net": TensorDictModule(net(), ["x"], ["y"])} for _ in range(2)])
        assert not stack.batched["net"]


def test_a_populations_normalized_reconstruction_is_each_members_own():
    members = []
    for seed in range(3):
        torch.manual_seed(seed)
        enc = make_encoder(ENCODERS["lstm"], 3, 2, hidden=6, embed_dim=3)
        enc.normalizer.fit(torch.randn(50, 3) * (seed + 1) * torch.tensor([1.0, 10.0, 100.0]))
        members.append({"loss": ReconstructionLoss(enc, make_decoder(ENCODERS["lstm"], 3, 2, hidden=6, embed_dim=3),
                                                   normalized=True)})
    stack = StackedModules(members)
    assert stack.batched["loss"]
    td = TensorDict({keys.OBS: torch.randn(3, 4, 5, 3) * 10, keys.ACTION: torch.rand(3, 4, 5, 2)}, [3, 4, 5])
    together = stack.call("loss", td)[keys.LOSS_RECONSTRUCTION]
    for k, m in enumerate(members):
        torch.testing.assert_close(together[k], m["loss"](td[k].clone())[keys.LOSS_RECONSTRUCTION])

def test_member_linear_is_each_members_own_product():
    x, w, b = torch.randn(3, 4, 5, 2), torch.randn(3, 6, 2), torch.randn(3, 6)
    out = member_linear(x, w, b)
    assert out.shape == (3, 4, 5, 6)
    for k in range(3):
        torch.testing.assert_close(out[k], torch.nn.functional.linear(x[k], w[k], b[k]))
    torch.testing.assert_close(member_linear(x.flatten(0, 1), w), torch.matmul(x, w.unsqueeze(1).mT).flatten(0, 1))
    assert torch.equal(member_linear(x[0], w[0], b[0]), torch.nn.functional.linear(x[0], w[0], b[0]))


def test_members_must_agree_and_differ_where_they_should():
    a, b = _member(0), _member(1)
    with pytest.raises(ValueError, match="distinct names"):
        train_population([a, _member(0)], schedule=TrainSchedule(**SCHEDULE), progress=False)
    b.buffer = None
    with pytest.raises(ValueError, match="buffer"):
        train_population([a, b], schedule=TrainSchedule(**SCHEDULE), progress=False)
    with pytest.raises(ValueError, match="at least 2 members"):
        StackedModules([{"net": torch.nn.Linear(3, 2)}])
    with pytest.raises(ValueError, match="member 1's 'net' differs from member 0's"):
        StackedModules([{"net": torch.nn.Linear(3, 2)}, {"net": torch.nn.Linear(3, 4)}])
    with pytest.raises(ValueError, match="member 2's 'net' differs from member 0's"):
        StackedModules([{"net": torch.nn.Linear(3, 2)}, {"net": torch.nn.Linear(3, 2)}, {"net": torch.nn.Linear(3, 4)}])
    with pytest.raises(ValueError, match=r"member 1's 'net' differs.*\('0', 'bias'\)"):  # a parameter member 0 lacks
        StackedModules([{"net": torch.nn.Sequential(torch.nn.Linear(3, 2, bias=False))},
                        {"net": torch.nn.Sequential(torch.nn.Linear(3, 2))}])


def test_a_population_shows_one_bar_with_its_members_mean(capsys):
    members = [_member(s) for s in (0, 1)]
    for m in members:
        m.name = f"paper loop/seed{m.name[-1]}"  # names with a slash, as the recipe's
    metrics = train_population(members, schedule=TrainSchedule(iterations=3, warmup=1, checkpoint_every=0))
    err = capsys.readouterr().err
    assert "paper loop/seed0 x2" in err
    mean = sum(m[f"paper loop/seed{k}/loss_reconstruction"] for k, m in enumerate(metrics)) / 2
    assert f"loss_reconstruction={mean:.4g}" in err and "embedding_spread=" in err


def test_update_threads_apply_to_a_populations_updates_only(monkeypatch):
    calls, original = [], torch.set_num_threads
    monkeypatch.setattr(torch, "set_num_threads", lambda n: (calls.append(n), original(n)))
    before = torch.get_num_threads()
    schedule = TrainSchedule(iterations=2, warmup=0, checkpoint_every=0)
    train_population([_member(0)], schedule=schedule, progress=False, update_threads=2)
    assert calls == []  # one member keeps torch's own setting
    train_population([_member(0), _member(1)], schedule=schedule, progress=False, update_threads=2)
    assert calls == [2, before] * 4  # two updates per iteration, each restoring the setting
    calls.clear()
    train_population([_member(0), _member(1)], schedule=schedule, progress=False, update_threads=0)
    assert calls[0] == len(os.sched_getaffinity(0)) and torch.get_num_threads() == before
    calls.clear()
    train_population([_member(0), _member(1)], schedule=schedule, progress=False)
    assert calls == []


def test_a_population_needs_its_own_checkpointer_exactly_when_its_members_have_theirs(tmp_path):
    schedule = TrainSchedule(**SCHEDULE)
    with pytest.raises(ValueError, match="needs its own checkpointer"):
        train_population([_member(s, tmp_path) for s in (0, 1)], schedule=schedule, progress=False)
    with pytest.raises(ValueError, match="needs its own checkpointer"):
        train_population([_member(s) for s in (0, 1)], schedule=schedule, progress=False,
                         checkpointer=Checkpointer(tmp_path / "population", body="cheetah"))


def test_a_population_killed_after_its_last_save_writes_its_members_on_the_resume(tmp_path, monkeypatch):
    import intersad.training as training

    def die(*args):
        raise _Interrupt

    schedule = TrainSchedule(**{**SCHEDULE, "checkpoint_every": 4})
    population = Checkpointer(tmp_path / "population", body="cheetah")
    straight = [_member(s, tmp_path / "a") for s in (0, 1)]
    train_population(straight, schedule=schedule, progress=False,
                     checkpointer=Checkpointer(tmp_path / "a" / "population", body="cheetah"))
    with monkeypatch.context() as m:
        m.setattr(training, "_write_members", die)
        with pytest.raises(_Interrupt):
            train_population([_member(s, tmp_path) for s in (0, 1)], schedule=schedule, progress=False,
                             checkpointer=population)
    assert population.load()["done"] and not (tmp_path / "seed0" / "checkpoint.pt").exists()
    resumed = [_member(s, tmp_path) for s in (0, 1)]
    assert train_population(resumed, schedule=schedule, progress=False, checkpointer=population) == [{}, {}]
    assert not population.exists()
    for seed, a, b in zip((0, 1), straight, resumed):
        assert Checkpointer(tmp_path / f"seed{seed}", body="cheetah").load()["done"]
        for x, y in zip(_weights(a), _weights(b)):
            assert torch.equal(x, y)


def test_a_run_resumes_a_seed_started_alone_alone_and_trains_the_rest_as_a_population(tmp_path):
    from omegaconf import OmegaConf

    from intersad.run import Run, Variant

    cfg = OmegaConf.create({
        "run_dir": str(tmp_path), "seed": 0, "torch_threads": 1, "progress": False,
        "logger": {"backend": "none", "project": "x", "mode": "offline"},
        "train": {"seeds": 3, "population": True, "iterations": 8, "warmup": 3, "lr_model": 1e-3,
                  "lr_policy": 1e-3, "grad_clip": 0.1, "checkpoint_every": 4, "log_every": 1, "select_every": 2,
                  "snapshot_every": 0},
    })
    variant = Variant("paper")

    def kw(seed, stop_at=None):
        m = _member(seed, tmp_path, stop_at=stop_at)
        return dict(env=m.env, policy=m.policy, model_loss=m.model_loss, sen_loss=m.sen_loss, buffer=m.buffer,
                    on_first_batch=m.on_first_batch, select=m.select)

    run = Run(cfg, kind="cheetah", exp_name="t")
    with pytest.raises(_Interrupt):  # seed 0 started alone (train.population=false), killed after iteration 4
        run.train(variant, seed=0, **kw(0, stop_at=7))
    members = {s: kw(s) for s in (0, 1, 2)}
    run.train_population(variant, members)
    for seed in (0, 1, 2):
        assert Checkpointer(tmp_path / "checkpoints" / "paper" / f"seed{seed}", body="cheetah").load()["done"]
    alone = _member(0)
    train(env=alone.env, policy=alone.policy, model_loss=alone.model_loss, sen_loss=alone.sen_loss,
          buffer=alone.buffer, schedule=run._schedule(), name="x", on_first_batch=alone.on_first_batch,
          select=alone.select, progress=False)
    resumed = Member(**members[0])
    for a, b in zip(_weights(resumed), _weights(alone)):
        assert torch.equal(a, b)  # resumed alone from its own checkpoint: bit for bit an uninterrupted run
    assert not list((tmp_path / "checkpoints").glob("**/population_*/checkpoint.pt"))




def test_a_module_call_does_not_search_sys_path(monkeypatch):
    # tensordict asks importlib for pandas on every TensorDictModule output: installed (a dependency),
    # it is found in sys.modules after the first; absent, every call would search sys.path
    import importlib.machinery
    policy, td = make_policy(3, 2, hidden=(4,)), TensorDict({keys.OBS: torch.zeros(5, 3)}, [5])
    policy(td.clone())
    searched = []
    find_spec = importlib.machinery.PathFinder.find_spec.__func__
    monkeypatch.setattr(importlib.machinery.PathFinder, "find_spec",
                        classmethod(lambda cls, name, *a, **k: searched.append(name) or find_spec(cls, name, *a, **k)))
    policy(td.clone())
    assert searched == []


def test_a_checkpointed_population_keeps_each_members_selected_policy(tmp_path):
    # the last save writes the population's stack back into the members: it must hold the selection
    members, seen = [_member(s, tmp_path) for s in (0, 1)], {0: [], 1: []}

    def select(k):
        def score(p):
            seen[k].append([x.detach().clone() for x in p.parameters()])
            return [5.0, 1.0, 3.0][len(seen[k]) - 1]  # the second of three selections is the best
        return score

    for k, m in enumerate(members):
        m.select = select(k)
    train_population(members, schedule=TrainSchedule(**{**SCHEDULE, "checkpoint_every": 4}), progress=False,
                     checkpointer=Checkpointer(tmp_path / "population", body="cheetah"))
    for k, m in enumerate(members):
        saved = Checkpointer(tmp_path / f"seed{k}", body="cheetah").load()["state_dicts"]["policy"]
        for kept, chosen, stored in zip(m.policy.parameters(), seen[k][1], saved.values()):
            assert torch.equal(kept, chosen) and torch.equal(stored, chosen)
        assert not all(torch.equal(a, b) for a, b in zip(seen[k][1], seen[k][2]))  # SEN moved on after it
