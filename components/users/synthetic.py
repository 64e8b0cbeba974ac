"""A built-in synthetic recommender-user fleet: ``SyntheticUsersEnv``, needing no model files.

The default user simulator on a fresh machine. It keeps VirtualTaobao's interface and state layout
(``components.users.users_env``: 91-d state = 88-d multi-one-hot profile, last clicks, last second
response, page count; 27-d action in [-1, 1]; reward = clicks on a page, 0..10) and its regime
under random recommendations (most pages 0 or 1 click), from a small documented generative model.

The population ("world", fixed by ``world_seed``, shared by every fleet like VirtualTaobao's
trained weights):
- category logits ``L_g ~ N(0, 1)`` for each of the 11 profile groups, and a taste map
  ``M ~ N(0, 1)^{27 x 88}``: each profile category pulls the user's taste over the 27 item
  attributes one way.
A user i (drawn once per fleet from ``user_seed``: system i is always the same user):
- profile ``x_i``: one category per group, sampled from ``softmax(L_g)``;
- base taste ``w_i = M x_i / sqrt(11) + preference_noise * e_i``, ``e_i ~ N(0, I_27)``: readable
  from the profile up to a small personal part, so a policy can learn what to show whom.
A page t with recommendation ``a_t`` (27 attribute weights in [-1, 1]) and current taste ``w_it``
(``w_i0 = w_i``):
- interest ``s = <w_it, a_t> / sqrt(27)``; the page's 10 clickable items need rising interest,
  item j (1..10) is clicked when ``s + xi > click_threshold + (j - 1) click_step``, with one
  ``xi ~ Logistic(0, click_noise)`` per page: clicks ``c_t`` in 0..10 (the reward) are an ordinal
  response, sharp in ``s``;
- second response (purchases) ``b_t ~ Binomial(c_t, sigmoid(s - 3))``, capped at 9;
- interest shift: ``w_i,t+1 = w_it + recovery (w_i - w_it) - satiation (c_t / 10) a_t
  + drift * n_t``, ``n_t ~ N(0, I_27)``: what was just clicked is wanted less, taste drifts and
  relaxes back to the base.
Random recommendations give ``s ~ N(0, 0.58)``: 87% of pages get 0 clicks, 11% one, 2% two (as
VirtualTaobao: 87%, 11%, 1.4%), so a fake click is buried in noise. A policy that reads the
profile can hold ``s`` between two thresholds (most users can reach ``s > 3.3``) and get the same
count page after page: then a fake click, up or down, stands out.

It must not add anomalies (see ``intersad.reward_anomalies``) nor read labels.
"""

from __future__ import annotations

import math

import torch

from components.users import users_env


class SyntheticUsersEnv(users_env.UsersEnv):
    """A fleet of ``num_users`` synthetic users, probed ``num_probe`` at a time for ``horizon`` pages.

    Args:
        num_users: N, users in the fleet.
        user_seed: seeds the users (profiles, base preferences).
        world_seed: seeds the population (category frequencies, profile-to-taste map).
        click_threshold, click_step, click_noise: the interest the first item needs, the step to
            each next one, and the scale of the page's logistic noise (module docstring).
        preference_noise: std of the personal part of the taste (the profile part has std ~1).
        satiation, recovery, drift: the interest shift between pages (module docstring).
        labels: bool ``[N]`` ground truth (default: all normal; a ``reward_anomaly`` ORs in its own).
        seed: seeds the clicks, interest drift and the base class's slot draws and noise.
        num_probe, horizon, obs_noise, device, reward_anomaly: see ``SystemsEnv`` (these, ``labels``
            and ``seed`` are keywords for ``UsersEnv``).
    """

    def __init__(
        self,
        num_users: int,
        *,
        user_seed: int = 0,
        world_seed: int = 0,
        click_threshold: float = 0.65,
        click_step: float = 0.5,
        click_noise: float = 0.05,
        preference_noise: float = 0.1,
        satiation: float = 0.3,
        recovery: float = 0.3,
        drift: float = 0.02,
        **fleet,
    ):
        for name, value in (("preference_noise", preference_noise), ("satiation", satiation), ("drift", drift)):
            if not value >= 0:
                raise ValueError(f"{name}={value} must be >= 0")
        for name, value in (("click_step", click_step), ("click_noise", click_noise)):
            if not value > 0:
                raise ValueError(f"{name}={value} must be > 0")
        if not 0 <= recovery <= 1:
            raise ValueError(f"recovery={recovery} must be in [0, 1]")
        if not math.isfinite(click_threshold):
            raise ValueError(f"click_threshold={click_threshold} must be finite")
        super().__init__(num_users, **fleet)
        self.click_threshold = float(click_threshold)
        self.click_step = float(click_step)
        self.click_noise = float(click_noise)
        self.satiation = float(satiation)
        self.recovery = float(recovery)
        self.drift = float(drift)

        world = users_env.generator(world_seed, "synthetic/world")
        category_logits = torch.randn(users_env.PROFILE_DIM, generator=world)
        taste_map = torch.randn(users_env.ACTION_DIM, users_env.PROFILE_DIM, generator=world)

        users = users_env.generator(user_seed, "synthetic/users")
        self.user_profile = users_env.sample_profiles(category_logits.expand(num_users, -1), users)
        personal = torch.randn(num_users, users_env.ACTION_DIM, generator=users)
        groups = len(users_env.GROUP_SIZES)
        self.base_preference = self.user_profile @ taste_map.T / math.sqrt(groups) + preference_noise * personal
        self._taste = torch.zeros(self.num_probe, users_env.ACTION_DIM)  # current taste of each slot

    @property
    def taste(self) -> torch.Tensor:
        """The current taste ``w_it [num_probe, 27]`` of the user in each slot: hidden from any probe (it
        observes the state alone); ``benchmarks/users_ceiling.py``'s oracle reads it."""
        return self._taste.clone()

    def _seed_systems(self, seed: int) -> None:
        self._responses = users_env.generator(seed, "synthetic/responses")

    def _reset_systems(self, system_index: torch.Tensor, slots: torch.Tensor) -> torch.Tensor:
        self._taste[slots] = self.base_preference[system_index]
        zeros = torch.zeros(system_index.numel())
        return users_env.user_state(self.user_profile[system_index], zeros, zeros, zeros)

    @torch.no_grad()  # the simulator is a black box: no gradient flows through the users
    def _step_systems(self, action: torch.Tensor):
        action = action.to(torch.float32)
        interest = (self._taste * action).sum(-1) / math.sqrt(users_env.ACTION_DIM)
        u = torch.rand(self.num_probe, generator=self._responses)
        noise = self.click_noise * (u.log() - (-u).log1p())  # Logistic(0, click_noise); u = 0 gives 0 clicks
        cleared = torch.floor((interest + noise - self.click_threshold) / self.click_step) + 1
        clicks = cleared.clamp(0, users_env.MAX_CLICKS)
        p_buy = torch.sigmoid(interest - 3.0)
        second = torch.binomial(clicks, p_buy.expand_as(clicks), generator=self._responses)
        second = second.clamp(max=users_env.MAX_SECOND)

        base = self.base_preference[self._slots]
        drift = torch.randn(self.num_probe, users_env.ACTION_DIM, generator=self._responses)
        self._taste = (
            self._taste
            + self.recovery * (base - self._taste)
            - self.satiation * (clicks / users_env.MAX_CLICKS).unsqueeze(-1) * action
            + self.drift * drift
        )
        page = (self._steps + 1).to(torch.float32)
        obs = users_env.user_state(self.user_profile[self._slots], clicks, second, page)
        return obs, clicks, torch.zeros(self.num_probe, dtype=torch.bool)
