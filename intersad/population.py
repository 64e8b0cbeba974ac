"""Population training's fleet: K member fleets probed together as one TorchRL env.

Member k is one training seed with everything of its own: its fleet (systems, initial states,
noise), policy, encoder-decoder, optimiser state and replay buffer. What the members share is the
work: ``PopulationFleet`` advances the K x B probed systems of all members in one
``mujoco.batch.Batch`` call, and ``intersad.stacking.StackedModules`` evaluates the K networks as
one call over their parameters stacked on a leading member dim. Each member computes what it
computes when trained alone, up to float rounding (``tests/test_population.py`` compares K = 3
against three separate runs).
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import EnvBase

from intersad import keys
from intersad.backends import BackendWindow, FastBackend, step_backend
from intersad.fleet import FleetEnv
from intersad.systems_env import step_fields


class PopulationFleet(EnvBase):
    """K member fleets probed together: one TorchRL env of batch ``[K, B]``.

    Member k keeps its randomness: it draws which systems it probes, their initial states and the
    observation noise from its own seeds, exactly as it would alone, and its bookkeeping (steps,
    instability) is its own. Only the physics is shared: one ``mujoco.batch.Batch`` of K x B
    slots, advanced in one call per control step. The members' slot bookkeeping (systems, steps,
    instability) lives in ``[K, B]`` tensors of this env, each member's a view of its row, so one
    step updates all members in one op.

    Args:
        members: fast-backend ``FleetEnv``s of the same body, B, T and control step (their
            systems may differ). They become views of this env: step the population, not them.
        nthread: threads of the shared batch (default: the first member's).
    """

    batch_locked = True

    def __init__(self, members: list[FleetEnv], nthread: int | None = None):
        if len(members) < 1:
            raise ValueError("PopulationFleet needs at least one member fleet")
        first = members[0]
        for k, m in enumerate(members):
            if not isinstance(m, FleetEnv) or m.backend != "fast":
                raise ValueError(f"member {k}: a PopulationFleet joins fast-backend FleetEnvs, got "
                                 f"{type(m).__name__}{'' if not isinstance(m, FleetEnv) else ' backend=' + m.backend}")
            same = {"body": (m.body.name, first.body.name), "num_probe": (m.num_probe, first.num_probe),
                    "horizon": (m.horizon, first.horizon), "control_timestep": (m.n_sub_steps, first.n_sub_steps)}
            wrong = {f: v for f, v in same.items() if v[0] != v[1]}
            if wrong:
                raise ValueError(f"member {k} differs from member 0 in {wrong} (member, first)")
        K, B = len(members), first.num_probe
        super().__init__(device=first.device, batch_size=torch.Size([K, B]))
        self.members, self.horizon, self.num_probe = list(members), first.horizon, B
        models = [model for m in members for model in m.models]
        threads = first.simulator.nthread if nthread is None else int(nthread)
        self._sim = FastBackend(first.body, first.layout, models, first.n_sub_steps, K * B, threads)
        self._offsets = [sum(m.num_systems for m in members[:k]) for k in range(K)]  # member k's systems' first index
        self._system0 = torch.tensor(self._offsets).unsqueeze(-1)
        self._system_ids = torch.cat([m.system_ids for m in members])
        self._labels = torch.cat([m.labels for m in members])
        self._slots, self._steps, self._unstable = (torch.stack(column) for column in zip(*(m.slot_state
                                                                                            for m in members)))
        for k, m in enumerate(members):
            m.run_on(BackendWindow(self._sim, k * B, self._offsets[k], B))
            # views of this env's rows: a member's own reset and this env's step update the same tensors
            m.share_slot_state(self._slots[k], self._steps[k], self._unstable[k])
        self.action_spec = first.action_spec.expand(K, *first.action_spec.shape)
        self._action_shape = self.action_spec.shape
        self.observation_spec = first.observation_spec.expand(K, *first.observation_spec.shape)
        self.reward_spec = first.reward_spec.expand(K, *first.reward_spec.shape)
        self.done_spec = first.done_spec.expand(K, *first.done_spec.shape)

    def _set_seed(self, seed: int | None) -> None:
        raise ValueError("a PopulationFleet is seeded by its members (each FleetEnv's own seed)")

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = None
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict["_reset"].reshape(self.batch_size)
        # each member draws its systems and initial states as it would alone; the backend then
        # restarts all of them in one reset, and each member draws its noise on what they show
        resetting = [k for k in range(len(self.members)) if mask is None or mask[k].any()]
        if not resetting:  # torchrl keeps what it has for entries not reset
            return self.full_done_spec.zero().update(self.full_observation_spec.zero())
        plans = []
        for k in resetting:
            m = self.members[k]
            slots, chosen = m.choose_slots(None if mask is None else mask[k])
            plans.append((slots, chosen, m.initial_states(chosen.numpy())))
        B = self.num_probe  # member k's systems and slots, as indices of the shared batch
        shared = [(chosen.numpy() + self._offsets[k], slots.numpy() + k * B, states)
                  for k, (slots, chosen, states) in zip(resetting, plans)]
        clean = self._sim.reset(*(np.concatenate(column) for column in zip(*shared)))
        outs, at = {}, 0
        for k, (slots, chosen, _) in zip(resetting, plans):
            n = len(slots)
            outs[k] = self.members[k].restart(slots, chosen, torch.from_numpy(clean[at:at + n]))
            at += n
        template = outs[resetting[0]]
        return torch.stack([outs[k] if k in outs else template.clone().zero_() for k in range(len(self.members))])

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict[keys.ACTION]
        if action.shape != self._action_shape:
            raise ValueError(f"PopulationFleet: action has shape {tuple(action.shape)}, "
                             f"expected {tuple(self._action_shape)}")
        if not torch.isfinite(action).all():
            for k, m in enumerate(self.members):
                m.check_action(action[k])  # names the member's systems
        K, B = self.batch_size
        obs, reward, unstable = (x.unflatten(0, (K, B)) for x in step_backend(self._sim, action.flatten(0, 1)))
        # what a member draws, it draws from its own generators, in the order it draws them alone
        for k, m in enumerate(self.members):
            reward[k] = m.observe_reward(reward[k])  # as received: each member's reward anomaly, if any
        self._steps += 1
        self._unstable |= unstable
        obs = torch.stack([m.observe(o) for m, o in zip(self.members, obs)])
        systems = self._slots + self._system0
        fields = step_fields(obs, reward, self._steps, self.horizon, self._system_ids[systems], self._labels[systems],
                             self._unstable)
        return TensorDict(fields, batch_size=self.batch_size, device=self.device)
