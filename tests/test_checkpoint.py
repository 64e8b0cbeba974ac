"""Checkpoints hold data, not code: read with weights_only, modules rebuilt from how they were built."""

import os
from pathlib import Path

import pytest
import torch

from components import registry
from intersad.checkpoint import Checkpointer, CheckpointError, load_checkpoint
from intersad.probes import SharedRandomSequence
from intersad.run import RESUME_FREE, run_signature


class RunsCode:
    """Unpickled, it creates the file ``marker``: a stand-in for whatever code a pickle may run."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return Path.touch, (self.marker,)


def _saved(tmp_path, modules, config=None, signature=None, **extra):
    checkpointer = Checkpointer(tmp_path, body="cheetah", config=config or {"test": {"detector": "iforest"}},
                                signature=signature)
    checkpointer.save(iteration=1, modules=modules, optimizers={}, done=True, extra=extra)
    return checkpointer


def test_a_checkpoint_whose_pickle_runs_code_is_refused_without_running_it(tmp_path):
    path = tmp_path / "checkpoint.pt"
    torch.save({"format": 2, "body": "cheetah", "config": {}, "builds": {}, "state_dicts": {}, "iteration": 0,
                "payload": RunsCode(tmp_path / "ran")}, path)
    with pytest.raises(CheckpointError, match="refused, it holds pickled Python objects"):
        load_checkpoint(path)
    assert not (tmp_path / "ran").exists()


def test_a_checkpoint_of_the_old_format_holding_whole_modules_is_refused_in_one_line(tmp_path):
    path = tmp_path / "checkpoint.pt"
    torch.save({"body": "cheetah", "config": {}, "modules": {"policy": torch.nn.Linear(2, 2)}, "iteration": 3}, path)
    with pytest.raises(CheckpointError) as error:
        load_checkpoint(path)
    assert "pickled Python objects" in str(error.value) and "\n" not in str(error.value)
    torch.save({"format": 1, "body": "cheetah", "config": {}, "builds": {}, "state_dicts": {}, "iteration": 3}, path)
    with pytest.raises(CheckpointError, match="format 1, this InterSAD reads format 2"):
        load_checkpoint(path)


@pytest.mark.parametrize("target", ["os.system", "subprocess.Popen", "builtins.eval", "no.such.Thing"])
def test_a_target_that_is_not_a_network_env_or_detector_class_is_refused_before_anything_is_built(tmp_path, target):
    marker = tmp_path / "ran"
    config = {"test": {"detector": {"_target_": "sklearn.ensemble.IsolationForest",
                                    "n_estimators": {"_target_": target, "command": f"touch {marker}"}}}}
    _saved(tmp_path, {"policy": SharedRandomSequence(3, 2)}, config=config)
    with pytest.raises(CheckpointError, match=f"test.detector.n_estimators names _target_ '{target}'"):
        load_checkpoint(tmp_path / "checkpoint.pt")
    assert not marker.exists()


def test_a_target_in_a_searchs_recorded_detector_is_refused_alike(tmp_path):
    marker = tmp_path / "ran"  # components.cli.checkpoint_method builds extra["detector"]
    _saved(tmp_path, {"policy": SharedRandomSequence(3, 2)},
           detector={"_target_": "subprocess.Popen", "args": f"touch {marker}"})
    with pytest.raises(CheckpointError, match="its extra.detector names _target_ 'subprocess.Popen'"):
        load_checkpoint(tmp_path / "checkpoint.pt")
    assert not marker.exists()


def test_a_detector_class_of_the_users_own_is_accepted(tmp_path):
    config = {"test": {"detector": {"_target_": "sklearn.ensemble.IsolationForest", "n_estimators": 5}}}
    _saved(tmp_path, {"policy": SharedRandomSequence(3, 2)}, config=config)
    assert load_checkpoint(tmp_path / "checkpoint.pt")["config"] == config


def test_a_checkpoint_of_another_run_is_refused_by_its_signature(tmp_path):
    _saved(tmp_path, {"policy": SharedRandomSequence(3, 2)}, signature="aaaa")
    with pytest.raises(CheckpointError, match="a checkpoint of another run"):
        Checkpointer(tmp_path, body="cheetah", signature="bbbb").load()
    assert Checkpointer(tmp_path, body="cheetah", signature="aaaa").load()["iteration"] == 1


def test_the_run_signature_ignores_what_a_resume_may_change_and_nothing_else():
    config = {"seed": 0, "run_dir": "a", "train": {"iterations": 10, "log_every": 5}, "model": {"hidden": 8}}
    same = {**config, "run_dir": "b", "train": {"iterations": 10, "log_every": 1}}
    assert "run_dir" in RESUME_FREE and run_signature(same) == run_signature(config)
    assert run_signature({**config, "model": {"hidden": 9}}) != run_signature(config)


@pytest.mark.parametrize("recipe", ["intersad_t", "intersad_r"])
def test_each_recipe_declares_its_own_resume_free_keys_and_each_is_one_of_its_config(recipe):
    """Every recipe's config has each key ``RESUME_FREE`` names; a recipe's own are its config's
    alone (another recipe's would be a key that cannot be typed there)."""
    import runpy

    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from intersad.config import flatten

    root = Path(__file__).resolve().parents[1]
    own = runpy.run_path(str(root / "recipes" / f"{recipe}.py"))["RESUME_FREE"]
    with initialize_config_dir(str(root / "recipes" / "config" / recipe), version_base=None):
        keys = [k for k, _ in flatten(OmegaConf.to_container(compose("config"), resolve=False))]
    missing = [f for f in (*RESUME_FREE, *own) if not any(k == f or k.startswith(f + ".") for k in keys)]
    assert not missing and not set(own) & set(RESUME_FREE), (missing, set(own) & set(RESUME_FREE))


def test_a_searched_probe_and_a_trained_loop_rebuild_from_their_checkpoint(tmp_path):
    probe = SharedRandomSequence(5, 3, seed=1)
    _saved(tmp_path / "probe", {"policy": probe})
    restored = registry.restore(load_checkpoint(tmp_path / "probe" / "checkpoint.pt"))
    assert set(restored) == {"policy"} and torch.equal(restored["policy"].actions, probe.actions)

    torch.manual_seed(0)
    sizes = dict(obs_dim=4, action_dim=3, hidden=8, embed_dim=2, horizon=5)
    policy = registry.build("policy", {"name": "mlp", "hidden": [16]}, obs_dim=4, action_dim=3)
    encoder, decoder = registry.build("encoder", "gru", **sizes), registry.build("decoder", "gru", **sizes)
    from intersad.losses import ReconstructionLoss

    _saved(tmp_path / "loop", {"policy": policy, "model_loss": ReconstructionLoss(encoder, decoder)})
    state = load_checkpoint(tmp_path / "loop" / "checkpoint.pt")
    assert set(state["builds"]) == {"policy", "model_loss.encoder", "model_loss.decoder"}
    restored = registry.restore(state)
    for original, rebuilt in ((policy, restored["policy"]), (encoder, restored["model_loss.encoder"])):
        assert type(rebuilt) is type(original)
        for (k, a), (_, b) in zip(original.state_dict().items(), rebuilt.state_dict().items()):
            assert torch.equal(a, b), k


def test_a_policy_trained_with_exploration_noise_rebuilds_without_it(tmp_path):
    # InterSAD-R trains TensorDictSequential(policy, AdditiveGaussianModule) (train.explore_std > 0): its
    # checkpoint's "policy" is the sequence, and the probe to screen with is the policy inside it.
    from tensordict.nn import TensorDictSequential
    from torchrl.data import Bounded
    from torchrl.modules import AdditiveGaussianModule

    policy = registry.build("policy", {"name": "mlp", "hidden": [16]}, obs_dim=4, action_dim=3)
    noisy = TensorDictSequential(policy, AdditiveGaussianModule(Bounded(-1.0, 1.0, shape=(3,)), std=0.5))
    _saved(tmp_path, {"policy": noisy})
    restored = registry.restore(load_checkpoint(tmp_path / "checkpoint.pt"))["policy"]
    assert type(restored) is type(policy)
    for (k, a), (_, b) in zip(policy.state_dict().items(), restored.state_dict().items()):
        assert torch.equal(a, b), k


def test_nothing_in_the_package_loads_a_file_with_weights_only_false():
    root = Path(__file__).resolve().parents[1]
    for folder in ("intersad", "components", "recipes"):
        for path in (root / folder).rglob("*.py"):
            text = path.read_text()
            assert "weights_only=False" not in text and "pickle.load(" not in text, os.fspath(path)
