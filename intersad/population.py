"""Population training: K independent InterSAD models trained in one loop, as one batch.

Member k is one training seed with everything of its own: its fleet (systems, initial states,
noise), policy, encoder-decoder, optimiser state and replay buffer. What the members share is the
work: ``PopulationFleet`` advances the K x B probed systems of all members in one
``mujoco.batch.Batch`` call, and ``StackedModules`` evaluates the K networks as one ``torch.vmap``
call over their parameters stacked on a leading dim. Each member computes what it computes when
trained alone, up to float rounding (``tests/test_population.py`` compares K = 3 against three
separate runs).
"""

from __future__ import annotations

import copy

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.envs import EnvBase

from intersad import keys
from intersad.fleet import FleetEnv, _FastBackend, step_backend


class StackedModules:
    """The same-architecture modules of K members, their parameters and buffers stacked on dim 0.

    Args:
        members: one ``{name: module}`` dict per member (e.g. policy, model loss, SEN loss). A
            tensor two of a member's modules share (the encoder inside both losses) stays one
            tensor in the stack, so an update through one module is seen by the other, as alone.

    ``call(name, td)`` runs member k's module on ``td[k]`` for every k at once. The members' own
    modules are not updated while the stack trains: ``write_back()`` copies the stack into them,
    ``pull()`` copies them into the stack (after a member's module was changed in place).
    """

    def __init__(self, members: list[dict[str, nn.Module]]):
        if len(members) < 2:
            raise ValueError(f"StackedModules needs at least 2 members, got {len(members)}")
        self.k, self.first = len(members), members[0]
        # calls swap the stacked tensors into a copy of member 0's modules, never into a member's own
        self.template = copy.deepcopy(members[0])
        self._pairs: list[tuple[torch.Tensor, list[torch.Tensor]]] = []  # (stacked, each member's own)
        stacked: dict[int, torch.Tensor] = {}
        self.params: dict[str, TensorDict] = {}
        for name, module in self.first.items():
            per = [TensorDict.from_module(m[name]) for m in members]
            paths = list(per[0].keys(include_nested=True, leaves_only=True))
            _check_same_shapes(per, paths, name)
            leaves = {}
            for path in paths:
                first = per[0].get(path)
                if id(first) not in stacked:
                    own = [p.get(path) for p in per]
                    value = torch.stack([t.detach() for t in own])
                    stacked[id(first)] = nn.Parameter(value) if isinstance(first, nn.Parameter) else value
                    self._pairs.append((stacked[id(first)], own))
                leaves[path] = stacked[id(first)]
            self.params[name] = TensorDict(leaves, batch_size=[self.k])
            missing = [n for n, p in module.named_parameters() if id(p) not in stacked]
            if missing:
                raise ValueError(f"{name!r}: parameters {missing[:3]} are not reachable by TensorDict.from_module")
        self._stacked_of = stacked

    def parameters(self, name: str) -> list[nn.Parameter]:
        """The stacked parameters of module ``name``, in the order of member 0's ``parameters()``."""
        return [self._stacked_of[id(p)] for p in self.first[name].parameters()]

    def call(self, name: str, tensordict: TensorDictBase) -> TensorDictBase:
        module = self.template[name]

        def one(params, td):
            with params.to_module(module):
                return module(td)

        return torch.vmap(one, (0, 0))(self.params[name], tensordict)

    @torch.no_grad()
    def write_back(self) -> None:
        for value, own in self._pairs:
            for k, t in enumerate(own):
                t.copy_(value[k])

    @torch.no_grad()
    def pull(self) -> None:
        for value, own in self._pairs:
            for k, t in enumerate(own):
                value[k].copy_(t)

    @torch.no_grad()
    def clip_grad_norm_(self, params, max_norm: float) -> torch.Tensor:
        """``torch.nn.utils.clip_grad_norm_`` for each member on its own slice of ``params``."""
        grads = [p.grad for p in params if p.grad is not None]
        norms = torch.stack([g.reshape(self.k, -1).norm(dim=1) for g in grads]).norm(dim=0)
        coef = (max_norm / (norms + 1e-6)).clamp(max=1.0)
        for g in grads:
            g.mul_(coef.reshape(-1, *(1,) * (g.ndim - 1)))
        return norms

    def optimizer_state(self, optimizer: torch.optim.Optimizer, k: int) -> dict:
        """Member ``k``'s part of ``optimizer``'s state dict: what its own optimizer would hold alone."""
        sd = optimizer.state_dict()
        state = {i: {n: (v[k].clone() if torch.is_tensor(v) and v.ndim else v) for n, v in s.items()}
                 for i, s in sd["state"].items()}
        return {"state": state, "param_groups": sd["param_groups"]}

    def load_optimizer_states(self, optimizer: torch.optim.Optimizer, states: list[dict]) -> None:
        """Stack the members' own optimizer state dicts into ``optimizer`` (the inverse of ``optimizer_state``)."""
        first = states[0]
        state = {i: {n: (torch.stack([s["state"][i][n] for s in states]) if torch.is_tensor(v) and v.ndim else v)
                     for n, v in first["state"][i].items()} for i in first["state"]}
        optimizer.load_state_dict({"state": state, "param_groups": first["param_groups"]})


def _check_same_shapes(per: list[TensorDict], paths: list, name: str) -> None:
    for k, p in enumerate(per[1:], start=1):
        wrong = [(path, tuple(per[0].get(path).shape), tuple(p.get(path, torch.empty(0)).shape)) for path in paths]
        wrong = [w for w in wrong if w[1] != w[2]] or sorted(set(p.keys(True, True)) - set(paths))
        if wrong:
            raise ValueError(f"member {k}'s {name!r} differs from member 0's: {wrong[:3]}")


class StackedPolicy(TensorDictModuleBase):
    """The members' policies as one module on a population's ``[K, B]`` batch (for the collector)."""

    def __init__(self, stack: StackedModules, name: str = "policy"):
        super().__init__()
        template = stack.template[name]
        self.in_keys, self.out_keys = list(template.in_keys), list(template.out_keys)
        self._stack, self._name = stack, name

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        out = self._stack.call(self._name, tensordict.select(*self.in_keys))
        return tensordict.update(out.select(*self.out_keys))


class _MemberSlots:
    """A member fleet's window on the population's backend: its B slots and N systems."""

    def __init__(self, shared: _FastBackend, slot0: int, system0: int, num_probe: int):
        self.shared, self.slot0, self.system0, self.num_probe = shared, slot0, system0, num_probe

    def reset(self, systems, slots, states):
        return self.shared.reset(systems + self.system0, slots + self.slot0, states)

    def step(self, action):
        raise RuntimeError("a PopulationFleet member is stepped by its population, not on its own")

    def physics_state(self):
        return self.shared.physics_state()[self.slot0:self.slot0 + self.num_probe]


class PopulationFleet(EnvBase):
    """K member fleets probed together: one TorchRL env of batch ``[K, B]``.

    Member k keeps its randomness: it draws which systems it probes, their initial states and the
    observation noise from its own seeds, exactly as it would alone, and its bookkeeping (steps,
    instability) is its own. Only the physics is shared: one ``mujoco.batch.Batch`` of K x B
    slots, advanced in one call per control step.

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
        threads = first._sim.nthread if nthread is None else int(nthread)
        self._sim = _FastBackend(first.body, first.layout, models, first.n_sub_steps, K * B, threads)
        system0 = 0
        for k, m in enumerate(members):
            m._sim = _MemberSlots(self._sim, k * B, system0, B)
            system0 += m.num_systems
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
        outs = []
        for k, m in enumerate(self.members):
            if mask is None:
                outs.append(m._reset())
            elif mask[k].any():
                outs.append(m._reset(TensorDict({"_reset": mask[k]}, batch_size=m.batch_size)))
            else:
                outs.append(None)  # not reset: torchrl keeps what it has for these entries
        template = next((o for o in outs if o is not None), None)
        if template is None:
            return self.full_done_spec.zero().update(self.full_observation_spec.zero())
        return torch.stack([template.clone().zero_() if o is None else o for o in outs])

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict[keys.ACTION]
        if action.shape != self._action_shape:
            raise ValueError(f"PopulationFleet: action has shape {tuple(action.shape)}, "
                             f"expected {tuple(self._action_shape)}")
        if not torch.isfinite(action).all():
            for k, m in enumerate(self.members):
                m._check_action(action[k])  # names the member's systems
        per_member = (x.split(self.num_probe) for x in step_backend(self._sim, action.flatten(0, 1)))
        fields = [m._advance(*step) for m, step in zip(self.members, zip(*per_member))]
        return TensorDict(_stack_fields(fields), batch_size=self.batch_size, device=self.device)


def _stack_fields(fields: list[dict]) -> dict:
    """The members' step fields (nested dicts of tensors) stacked on a new leading dim."""
    return {key: (_stack_fields if isinstance(value, dict) else torch.stack)([f[key] for f in fields])
            for key, value in fields[0].items()}
