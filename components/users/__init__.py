"""Recommender users as fleets of systems (InterSAD-R), and ``make_users`` to build one.

- ``SyntheticUsersEnv`` (``synthetic``): built in, needs no files, the default.
- ``VirtualTaobaoEnv`` (``virtualtaobao``): the released VirtualTaobao simulator (Shi et al.,
  AAAI 2019), read from a directory the caller names.
Both share VirtualTaobao's state layout (``users_env``). Anomalies (fake clicks) come from
``intersad.reward_anomalies``; this package must not decide what is anomalous by itself.
"""

from __future__ import annotations

import inspect
import os

from components.users import users_env
from components.users.synthetic import SyntheticUsersEnv
from components.users.virtualtaobao import VirtualTaobaoEnv
from intersad.reward_anomalies import FakeClicks
from intersad.systems_env import choose_anomalous

WEIGHTS_ENV_VAR = "INTERSAD_VIRTUALTAOBAO"

__all__ = ["SyntheticUsersEnv", "VirtualTaobaoEnv", "make_users", "WEIGHTS_ENV_VAR"]


def make_users(
    simulator: type = SyntheticUsersEnv,
    num_users: int = 1000,
    anomaly_ratio: float = 0.01,
    fake_click_ratio: float = 0.01,
    num_probe: int | None = None,
    horizon: int = 10,
    seed: int = 0,
    weights_dir: str | None = None,
    obs_noise: float = 0.0,
    **kwargs,
):
    """A fleet of ``num_users`` users, ``round(num_users * anomaly_ratio)`` of them fake-clickers.

    Args:
        simulator: the ``UsersEnv`` class, e.g. ``SyntheticUsersEnv`` or ``VirtualTaobaoEnv`` (short
            names "synthetic", "virtualtaobao" in ``components/registry.py``).
        anomaly_ratio: share of fake-clicking users (labels True).
        fake_click_ratio: share of a probe's ``horizon x 20`` items each fake-clicker fakes
            (0.005 / 0.01 / 0.015 -> 1 / 2 / 3 pages at T = 10; see ``FakeClicks``).
        seed: one seed for the whole fleet: its users, which of them fake, and the responses.
            Use different seeds for a training and a test fleet.
        weights_dir: the model directory of a simulator that reads one (VirtualTaobao); default:
            the ``INTERSAD_VIRTUALTAOBAO`` environment variable.
        num_probe, horizon, obs_noise: see ``intersad.systems_env.SystemsEnv``; ``kwargs`` go to ``simulator``.
    """
    if not (isinstance(simulator, type) and issubclass(simulator, users_env.UsersEnv)):
        raise TypeError(f"simulator={simulator!r}: expected a UsersEnv class (short names: components/registry.py)")
    anomalous = choose_anomalous(num_users, anomaly_ratio, seed=users_env.derive_seed(seed, "users/anomalous"))
    fakes = FakeClicks(anomalous, fake_click_ratio, horizon=horizon, items_per_page=users_env.PAGE_ITEMS,
                       max_clicks=users_env.MAX_CLICKS, seed=users_env.derive_seed(seed, "users/fake-sign"))
    common = dict(user_seed=seed, num_probe=num_probe, horizon=horizon, obs_noise=obs_noise, seed=seed,
                  reward_anomaly=fakes, **kwargs)
    if "weights_dir" in inspect.signature(simulator.__init__).parameters:  # (torchrl's metaclass hides the class's)
        weights_dir = weights_dir or os.environ.get(WEIGHTS_ENV_VAR)
        if not weights_dir:
            raise ValueError(
                f"{simulator.__name__} needs weights_dir (or the {WEIGHTS_ENV_VAR} environment variable): "
                "the directory holding VirtualTaobao's generator_model.pt, leave_model.pt, action_model.pt"
            )
        common["weights_dir"] = weights_dir
    return simulator(num_users=num_users, **common)
