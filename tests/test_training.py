"""The shared training loop: label-free policy selection, blind to labels, resumable bit for bit."""

import copy

import pytest
import torch
from tensordict.nn import TensorDictSequential
from torchrl.modules import AdditiveGaussianModule

from components import registry
from components.encoders import LSTMSeq, make_decoder, make_encoder
from components.policies import make_policy
from intersad import keys
from intersad.checkpoint import Checkpointer
from intersad.losses import ReconstructionLoss, SENLoss
from intersad.replay import make_trajectory_buffer
from intersad.training import TrainSchedule, train
from tests.test_recipes import _parts


def test_selection_keeps_the_best_scoring_policy(tmp_path):
    env, policy, model_loss, sen = _parts()
    scores, snapshots = iter([3.0, 1.0, 2.0]), []

    def select(p):
        snapshots.append([x.detach().clone() for x in p.parameters()])
        return next(scores)

    schedule = TrainSchedule(iterations=6, warmup=0, select_every=2, checkpoint_every=0)
    metrics = train(env=env, policy=policy, model_loss=model_loss, sen_loss=sen, schedule=schedule,
                    select=select, checkpointer=Checkpointer(tmp_path, body="cheetah"), progress=False)
    assert len(snapshots) == 3 and metrics["InterSAD/selected_iteration"] == 4
    for kept, chosen in zip(policy.parameters(), snapshots[1]):
        torch.testing.assert_close(kept, chosen)
    assert not all(torch.equal(a, b) for a, b in zip(snapshots[1], snapshots[2]))  # SEN did move on
    # the checkpoint holds the selected policy, so scoring a new fleet uses it too
    saved = Checkpointer(tmp_path, body="cheetah").load()["state_dicts"]["policy"]
    for kept, value in zip(policy.state_dict().values(), saved.values()):
        torch.testing.assert_close(kept, value)


def test_several_criteria_each_keep_their_own_policy_of_one_training_and_resume_with_it(tmp_path):
    def run(directory, iterations, resume_from=None):
        torch.manual_seed(0)
        env, policy, model_loss, sen = _parts()
        other = copy.deepcopy(policy)
        seen = []

        def first(p):
            seen.append([x.detach().clone() for x in p.parameters()])
            return [3.0, 1.0, 2.0, 5.0][len(seen) - 1]

        metrics = train(env=env, policy=policy, model_loss=model_loss, sen_loss=sen, progress=False,
                        schedule=TrainSchedule(iterations=iterations, warmup=0, select_every=2, checkpoint_every=2),
                        select={"spread": first, "proxy": lambda p: [2.0, 3.0, 1.0, 4.0][len(seen) - 1]},
                        selected={"proxy": other}, checkpointer=Checkpointer(directory, body="cheetah"))
        return policy, other, seen, metrics

    policy, other, seen, metrics = run(tmp_path / "a", 8)
    assert metrics["InterSAD/selected_iteration"] == 4 and metrics["InterSAD/selected_iteration_proxy"] == 6
    for kept, chosen in zip(policy.parameters(), seen[1]):
        torch.testing.assert_close(kept, chosen)
    for kept, chosen in zip(other.parameters(), seen[2]):
        torch.testing.assert_close(kept, chosen)
    # a finished run's resume loads both choices from its checkpoint
    again, again_other, _, _ = run(tmp_path / "a", 8)
    for a, b in zip(list(again.parameters()) + list(again_other.parameters()),
                    list(policy.parameters()) + list(other.parameters())):
        torch.testing.assert_close(a, b)
    env, policy, model_loss, sen = _parts()
    with pytest.raises(ValueError, match="selected names"):
        train(env=env, policy=policy, model_loss=model_loss, sen_loss=sen, progress=False,
              schedule=TrainSchedule(iterations=2, warmup=0, select_every=1), select={"a": len, "b": len})


def _contaminated_run(directory, iterations, relabel=None, snapshot_every=0):
    """A short training run on a fleet with 3 defective systems of 10; ``relabel(labels)`` replaces
    the labels the fleet reports (under ``keys.SYSTEM``) without touching its systems."""
    torch.manual_seed(0)
    env = registry.make_fleet("cheetah", num_systems=10, anomaly_ratio=0.3, num_probe=5, horizon=4, obs_noise=0.02,
                              seed=0)
    if relabel is not None:
        env.labels = relabel(env.labels.clone())
    obs_dim, act_dim = env.observation_spec[keys.OBS].shape[-1], env.action_spec.shape[-1]
    policy = make_policy(obs_dim, act_dim, hidden=(16, 16))
    enc, dec = (make(LSTMSeq, obs_dim, act_dim, hidden=8, embed_dim=4) for make in (make_encoder, make_decoder))
    model_loss = ReconstructionLoss(enc, dec)
    buffer = make_trajectory_buffer(100, scratch_dir=directory / "replay" / "storage", batch_size=5)
    train(env=env, policy=policy, model_loss=model_loss, sen_loss=SENLoss(policy, enc), buffer=buffer,
          schedule=TrainSchedule(iterations=iterations, warmup=1, checkpoint_every=2,
                                 **({"snapshot_every": snapshot_every} if snapshot_every else {})),  # default: none
          checkpointer=Checkpointer(directory / "ckpt", body="cheetah"), progress=False)
    return env, {**{f"policy.{k}": v for k, v in policy.state_dict().items()},
                 **{f"model.{k}": v for k, v in model_loss.state_dict().items()}}


def test_training_is_blind_to_the_labels(tmp_path):
    """The same run on a contaminated training fleet, its labels scrambled (other systems labelled
    anomalous, or every label flipped), ends on the same weights, bit for bit."""
    env, weights = _contaminated_run(tmp_path / "true", iterations=2)
    assert env.labels.sum() == 3

    def others(labels):  # three other systems labelled anomalous: every probed batch keeps its size and mix
        return labels.roll(1)

    for name, relabel in (("others", others), ("flipped", torch.logical_not)):
        scrambled_env, scrambled = _contaminated_run(tmp_path / name, iterations=2, relabel=relabel)
        assert torch.equal(scrambled_env.labels, relabel(env.labels))
        assert not torch.equal(scrambled_env.labels, env.labels)
        assert weights.keys() == scrambled.keys()
        for key, value in weights.items():
            assert torch.equal(value, scrambled[key]), (name, key)
    _, initial = _contaminated_run(tmp_path / "untrained", iterations=0)
    moved = [key for key, value in weights.items() if not torch.equal(value, initial[key])]
    assert any(k.startswith("policy.") for k in moved) and any(k.startswith("model.") for k in moved)


def test_snapshots_record_the_weights_on_the_way_and_change_nothing(tmp_path):
    _, plain = _contaminated_run(tmp_path / "plain", iterations=4)
    _, weights = _contaminated_run(tmp_path / "snap", iterations=4, snapshot_every=2)
    assert all(torch.equal(v, weights[k]) for k, v in plain.items())  # the same training
    paths = sorted((tmp_path / "snap" / "ckpt" / "snapshots").glob("*.pt"))
    assert [p.stem for p in paths] == ["000000", "000002", "000004"]
    first, last = (torch.load(p, weights_only=True) for p in (paths[0], paths[-1]))
    assert last["iteration"] == 4 and all(torch.equal(v, weights[f"policy.{k}"]) for k, v in last["policy"].items())
    assert any(not torch.equal(v, last["policy"][k]) for k, v in first["policy"].items())  # SEN moved it
    assert not (tmp_path / "plain" / "ckpt" / "snapshots").exists()


def test_interrupted_training_resumes_bit_for_bit(tmp_path):
    """Stopped after a checkpoint and resumed, a run ends exactly where the uninterrupted one does."""
    _, straight = _contaminated_run(tmp_path / "straight", iterations=4)
    _contaminated_run(tmp_path / "resumed", iterations=2)  # "interrupted" at the checkpoint of iteration 2
    _, resumed = _contaminated_run(tmp_path / "resumed", iterations=4)
    assert Checkpointer(tmp_path / "resumed" / "ckpt", body="cheetah").load()["iteration"] == 4
    for name, value in straight.items():
        assert torch.equal(value, resumed[name]), name


class _Interrupt(Exception):
    """Stands for Ctrl-C / a kill at one iteration: raised from ``select``, before that iteration's checkpoint."""


class _Recorder:
    """A logger and checkpointer spy: what was logged at which step, which iterations were saved."""

    def __init__(self):
        self.logged = []

    def log_scalar(self, key, value, step):
        self.logged.append((key, step))


def _run(directory, *, iterations, checkpoint_every, capacity, stop_at=None, warmup=1, logger=None, noise=False,
         **kw):
    """Cheetah run of B=4; with ``stop_at`` it dies at that iteration (after its updates, before any save);
    with ``noise`` the fleet is probed with Gaussian exploration on the actions (as InterSAD-R trains)."""
    env, policy, model_loss, sen = _parts()
    if noise:
        kw["policy"] = TensorDictSequential(policy, AdditiveGaussianModule(env.action_spec[0], sigma_init=1.0,
                                                                           sigma_end=1.0, std=0.1, safe=True))
    buffer = make_trajectory_buffer(capacity, scratch_dir=directory / "replay" / "storage", batch_size=4)

    def select(p):
        if select.calls == stop_at:
            raise _Interrupt
        select.calls += 1
        return 0.0

    select.calls = 1 + warmup  # select runs every iteration after the warm-up: counts the iteration
    schedule = TrainSchedule(iterations=iterations, warmup=warmup, checkpoint_every=checkpoint_every, select_every=1,
                             log_every=1)
    kw.setdefault("policy", policy)
    try:
        metrics = train(env=env, model_loss=model_loss, sen_loss=sen, buffer=buffer, schedule=schedule,
                        checkpointer=Checkpointer(directory / "ckpt", body="cheetah"), progress=False, select=select,
                        logger=logger, **kw)
    except _Interrupt:
        return None
    return metrics, [p.detach().clone() for p in list(policy.parameters()) + list(model_loss.parameters())], buffer


# (iterations, checkpoint_every, capacity, where the first process dies): after a checkpoint with a
# buffer that has wrapped over slots the checkpoint holds; before the first checkpoint; one
# iteration before the end.
# An exploring probe (noise on the actions) resumes exactly too.
@pytest.mark.parametrize("iterations,every,capacity,stop_at,noise",
                         [(8, 4, 20, 7, False), (8, 4, 1000, 2, False), (5, 4, 1000, 5, False), (8, 4, 1000, 7, True)])
def test_a_run_interrupted_anywhere_resumes_to_the_uninterrupted_weights(tmp_path, iterations, every, capacity,
                                                                          stop_at, noise):
    run = dict(iterations=iterations, checkpoint_every=every, capacity=capacity, noise=noise)
    _, straight, _ = _run(tmp_path / "a", **run)
    assert _run(tmp_path / "b", stop_at=stop_at, **run) is None
    _, resumed, buffer = _run(tmp_path / "b", **run)
    assert len(buffer) == min(capacity, iterations * 4)
    for a, b in zip(straight, resumed):
        assert torch.equal(a, b)


def test_a_finished_run_trains_no_further_and_a_fresh_one_runs_every_iteration(tmp_path):
    metrics, weights, buffer = _run(tmp_path, iterations=3, checkpoint_every=0, capacity=1000)
    assert len(buffer) == 3 * 4 and Checkpointer(tmp_path / "ckpt", body="cheetah").load()["iteration"] == 3
    assert {"InterSAD/loss_reconstruction", "InterSAD/loss_sen", "InterSAD/embedding_spread",
            "InterSAD/task_reward"} <= set(metrics)
    again, weights_again, _ = _run(tmp_path, iterations=3, checkpoint_every=0, capacity=1000)
    assert again == {}
    for a, b in zip(weights, weights_again):
        assert torch.equal(a, b)


def test_logs_every_log_every_and_checkpoints_every_checkpoint_every_and_at_the_end(tmp_path):
    logger, saved = _Recorder(), []

    class Spy(Checkpointer):
        def snapshot(self, **kw):
            saved.append(kw["iteration"])
            return super().snapshot(**kw)

    env, policy, model_loss, sen = _parts()
    schedule = TrainSchedule(iterations=7, warmup=1, checkpoint_every=3, log_every=2)
    train(env=env, policy=policy, model_loss=model_loss, sen_loss=sen, schedule=schedule, logger=logger,
          checkpointer=Spy(tmp_path, body="cheetah"), progress=False)
    assert saved == [3, 6, 7]
    assert sorted({step for _, step in logger.logged}) == [2, 4, 6]
    assert ("InterSAD/loss_reconstruction", 2) in logger.logged and ("InterSAD/task_reward", 6) in logger.logged
    # the loop's phases are timed into the logs, as torchrl's scripts do (SEN only after the warm-up)
    assert {("InterSAD/time/collect", 2), ("InterSAD/time/model", 2), ("InterSAD/time/sen", 6)} <= set(logger.logged)
    saved.clear()
    train(env=env, policy=policy, model_loss=model_loss, sen_loss=sen, progress=False,
          schedule=TrainSchedule(iterations=9, warmup=1, checkpoint_every=0),
          checkpointer=Spy(tmp_path / "b", body="cheetah"))
    assert saved == [9]  # checkpoint_every=0: only the end


def test_a_loop_logs_the_time_of_its_own_phases_only():
    """torchrl's timers are process-wide: a loop without SEN, run after one with it, logs no SEN time
    (the earlier loop's timer is still registered, erased to 0)."""
    env, policy, model_loss, sen = _parts()
    train(env=env, policy=policy, model_loss=model_loss, sen_loss=sen, logger=_Recorder(), progress=False,
          schedule=TrainSchedule(iterations=3, warmup=1, checkpoint_every=0, log_every=1))
    env, policy, model_loss, _ = _parts()
    logger = _Recorder()
    train(env=env, policy=policy, model_loss=model_loss, sen_loss=None, logger=logger, progress=False,
          schedule=TrainSchedule(iterations=2, warmup=0, checkpoint_every=0, log_every=1))
    logged = {key for key, _ in logger.logged}
    assert "InterSAD/time/model" in logged and not [k for k in logged if k.endswith("/time/sen")]


def test_the_warmup_runs_sen_forward_only_where_it_logs_and_log_every_0_logs_nothing():
    env, policy, model_loss, sen = _parts()
    calls, logger = [], _Recorder()
    sen.register_forward_hook(lambda module, args, out: calls.append(torch.is_grad_enabled()))
    train(env=env, policy=policy, model_loss=model_loss, sen_loss=sen, logger=logger, progress=False,
          schedule=TrainSchedule(iterations=9, warmup=6, checkpoint_every=0, log_every=3))
    # warm-up: its first iteration (the bar's first figures), then iterations 3 and 6; SEN updates 7-9
    assert calls == [False, False, False, True, True, True]
    assert ("InterSAD/embedding_spread", 3) in logger.logged and ("InterSAD/embedding_spread", 9) in logger.logged
    logger.logged.clear()
    train(env=env, policy=policy, model_loss=model_loss, sen_loss=sen, logger=logger, progress=False,
          schedule=TrainSchedule(iterations=3, warmup=1, checkpoint_every=0, log_every=0))
    assert logger.logged == []


def test_sen_moves_the_policy_only_after_the_warmup_and_never_without_sen():
    def policy_after(iterations, warmup, sen_on=True):
        env, policy, model_loss, sen = _parts()
        before = [p.detach().clone() for p in policy.parameters()]
        untrained = [p.detach().clone() for p in model_loss.parameters()]
        calls = []

        def first_batch(batch):
            calls.append(batch)
            assert all(torch.equal(a, b) for a, b in zip(untrained, model_loss.parameters()))  # before any update

        train(env=env, policy=policy, model_loss=model_loss, sen_loss=sen if sen_on else None, progress=False,
              schedule=TrainSchedule(iterations=iterations, warmup=warmup, checkpoint_every=0),
              on_first_batch=first_batch)
        assert len(calls) == 1 and keys.SYSTEM not in calls[0].keys()  # once, the first batch, labels excluded
        return all(torch.equal(a, b) for a, b in zip(before, policy.parameters()))

    assert policy_after(3, warmup=3)  # still warming up
    assert not policy_after(4, warmup=3)  # one SEN step
    assert policy_after(4, warmup=1, sen_on=False)  # the w/o SEN ablation


def test_selection_ties_keep_the_earliest_policy(tmp_path):
    env, policy, model_loss, sen = _parts()
    metrics = train(env=env, policy=policy, model_loss=model_loss, sen_loss=sen, select=lambda p: 1.0,
                    schedule=TrainSchedule(iterations=5, warmup=1, select_every=2, checkpoint_every=0), progress=False)
    assert metrics["InterSAD/selected_iteration"] == 2


def test_the_schedule_defaults_are_the_papers_and_bad_values_are_refused():
    assert TrainSchedule() == TrainSchedule(iterations=4500, warmup=1000, lr_model=1e-3, lr_policy=1e-3,
                                            grad_clip=0.1, checkpoint_every=500, log_every=10, select_every=0)
    TrainSchedule(iterations=0, warmup=0, checkpoint_every=0, select_every=0, lr_model=1e-9)  # the extremes
    for bad in ({"iterations": -1}, {"warmup": 1.5}, {"log_every": "10"}, {"lr_model": 0}, {"lr_policy": -1e-3},
                {"grad_clip": float("inf")}, {"lr_model": float("nan")}, {"lr_policy": "1e-3"}):
        with pytest.raises(ValueError, match=f"train.{next(iter(bad))}="):
            TrainSchedule(**bad)


def test_training_shows_a_progress_bar_by_default(capsys):
    env, policy, model_loss, sen = _parts()
    train(env=env, policy=policy, model_loss=model_loss, sen_loss=sen, name="probe-training",
          schedule=TrainSchedule(iterations=2, warmup=1, checkpoint_every=0))
    assert "probe-training" in capsys.readouterr().err
