"""VirtualTaobao users as a fleet of systems: ``VirtualTaobaoEnv``.

Re-implements, batched in torch, the released VirtualTaobao-v0 user simulator of
Jing-Cheng Shi, Yang Yu, Qing Da, Shi-Yong Chen and An-Xiang Zeng, "Virtual-Taobao: Virtualizing
real-world online retail environment for reinforcement learning", AAAI 2019
(github.com/eyounx/VirtualTaobao; its authors allow free use with credit to that paper).

Each user is one system. The user generator maps z ~ U[0,1)^128 to 88 logits, 11 groups are
softmaxed and sampled into a multi-one-hot profile; users are generated once per fleet from
``user_seed``, so system i is always the same user. A page: the response model takes
(profile, page count, action 27) and samples the clicks a in 0..10 (the reward) and a second
response b in 0..9. The state is (profile, a, b, page count), 91-d, starting at (profile, 0, 0, 0).

Session length. VirtualTaobao's leave model draws a session length L in 0..100 per user and its gym
env ends the session, and swaps in a new user, when the page count reaches L; 78% of its users have
L < 10 (median 4). Probing needs T pages from the same user, and the InterSAD authors' code
(github.com/guanchuwang/InterSAD, EPGR/) stepped every user exactly T = 10 times and ignored
``done``. So do we: L is drawn once per user (``session_length``, for information) and never ends
a probe; the page count fed to the response model runs 0..T-1, inside the 0..100 it was trained on.

Random recommendations get 0 clicks on 87% of pages and 1 on 11%. The response model saturates,
though: one constant recommendation (found by gradient ascent on the expected clicks) makes every
user click exactly 5 times on every page, so a probing policy can remove the click noise entirely.

The model files are data: the caller names their directory, nothing is downloaded, and each
file's sha1 is checked against the released one. This module must not add anomalies (see
``intersad.reward_anomalies``) nor read labels.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import torch
from torch import nn

from components.users import users_env

SHA1 = {
    "generator_model.pt": "0439add66cb3b478ce91573f498befa7822d3091",
    "leave_model.pt": "f62a31f60e167e608eb9e9fd2297644187a76a68",
    "action_model.pt": "15edbcb8be31caebbea0af7487bc2ef282b1e892",
}
_LAYERS = {  # Linear sizes of each nn.Sequential, LeakyReLU between them
    "generator_model.pt": (128, 128, users_env.PROFILE_DIM),
    "leave_model.pt": (users_env.PROFILE_DIM, 128, 256, 101),
    "action_model.pt": (users_env.PROFILE_DIM + 1 + users_env.ACTION_DIM, 128, 256, 11 + 10),
}
SEED_DIM = 128


def _mlp(sizes: tuple[int, ...]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (n_in, n_out) in enumerate(zip(sizes[:-1], sizes[1:])):
        if i:
            layers.append(nn.LeakyReLU())
        layers.append(nn.Linear(n_in, n_out))
    return nn.Sequential(*layers)


def load_models(weights_dir: str | Path) -> dict[str, nn.Sequential]:
    """Load and sha1-check the three VirtualTaobao networks from ``weights_dir``.

    Returns ``{"generator_model.pt": ..., "leave_model.pt": ..., "action_model.pt": ...}`` in eval
    mode without gradients. Raises ``FileNotFoundError`` naming the directory and the missing file,
    ``ValueError`` naming a file whose sha1 differs from the released one.
    """
    root = Path(weights_dir).expanduser()
    models = {}
    for name, sha1 in SHA1.items():
        path = root / name
        if not path.is_file():
            raise FileNotFoundError(
                f"VirtualTaobao model file {name!r} not found in weights_dir={str(root)!r} "
                f"(expected {sorted(SHA1)}; they come from github.com/eyounx/VirtualTaobao, virtualTB/data/)"
            )
        got = hashlib.sha1(path.read_bytes()).hexdigest()
        if got != sha1:
            raise ValueError(f"VirtualTaobao model file {str(path)!r} has sha1 {got}, expected the released {sha1}")
        net = _mlp(_LAYERS[name])
        net.load_state_dict(torch.load(path, weights_only=True))
        models[name] = net.eval().requires_grad_(False)
    return models


class VirtualTaobaoEnv(users_env.UsersEnv):
    """A fleet of ``num_users`` VirtualTaobao users, probed ``num_probe`` at a time for ``horizon`` pages.

    Args:
        weights_dir: directory holding ``generator_model.pt``, ``leave_model.pt``, ``action_model.pt``.
        num_users: N, users in the fleet.
        user_seed: seeds the users (profiles and session lengths); fleets with the same
            ``user_seed`` and ``num_users`` hold the same users.
        labels: bool ``[N]`` ground truth (default: all normal; a ``reward_anomaly`` ORs in its own).
        seed: seeds the responses (clicks) and the base class's slot draws and noise.
        num_probe, horizon, obs_noise, device, reward_anomaly: see ``SystemsEnv`` (these, ``labels``
            and ``seed`` are keywords for ``UsersEnv``).

    Observation ``[B, 91]``: profile (88), last clicks a, last second response b, page count.
    Action ``[B, 27]`` in [-1, 1]. Reward: clicks on the page, 0..10.
    """

    def __init__(
        self,
        weights_dir: str | Path,
        num_users: int,
        *,
        user_seed: int = 0,
        **fleet,
    ):
        models = load_models(weights_dir)
        super().__init__(num_users, **fleet)
        self.response_model = models["action_model.pt"]
        gen = users_env.generator(user_seed, "virtualtaobao/users")
        with torch.no_grad():
            z = torch.rand(num_users, SEED_DIM, generator=gen)
            self.user_profile = users_env.sample_profiles(models["generator_model.pt"](z), gen)
            leave_logits = models["leave_model.pt"](self.user_profile)
            self.session_length = torch.multinomial(leave_logits.softmax(-1), 1, generator=gen).squeeze(-1)

    def _seed_systems(self, seed: int) -> None:
        self._responses = users_env.generator(seed, "virtualtaobao/responses")

    def _reset_systems(self, system_index: torch.Tensor, slots: torch.Tensor) -> torch.Tensor:
        zeros = torch.zeros(system_index.numel())
        return users_env.user_state(self.user_profile[system_index], zeros, zeros, zeros)

    @torch.no_grad()
    def _step_systems(self, action: torch.Tensor):
        profile = self.user_profile[self._slots]
        page = self._steps.to(torch.float32)  # pages shown before this one, as VirtualTaobao's total_c
        logits = self.response_model(torch.cat([profile, page.unsqueeze(-1), action.to(torch.float32)], dim=-1))
        a = torch.multinomial(logits[:, :11].softmax(-1), 1, generator=self._responses).squeeze(-1)
        b = torch.multinomial(logits[:, 11:].softmax(-1), 1, generator=self._responses).squeeze(-1)
        obs = users_env.user_state(profile, a, b, page + 1)
        return obs, a.to(torch.float32), torch.zeros(self.num_probe, dtype=torch.bool)
