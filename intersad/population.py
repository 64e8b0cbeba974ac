"""Population training: K independent InterSAD models trained in one loop, as one batch.

Member k is one training seed with everything of its own: its fleet (systems, initial states,
noise), policy, encoder-decoder, optimiser state and replay buffer. What the members share is the
work: ``PopulationFleet`` advances the K x B probed systems of all members in one
``mujoco.batch.Batch`` call, and ``StackedModules`` evaluates the K networks as one call over their
parameters stacked on a leading member dim. Each member computes what it computes when trained
alone, up to float rounding (``tests/test_population.py`` compares K = 3 against three separate
runs).

How the K networks run as one call. A module that is *member-batched* runs on the stacked
parameters directly: its input's leading dims hold the K members' rows, member-major (a ``[K, B, T]``
batch, or those rows flattened), and each layer with parameters applies member k's to member k's
rows: ``member_linear`` is one ``torch.baddbmm`` for the K products. Every other module runs under
``torch.vmap`` over the stacked parameters, which is as exact but, for networks this small, costs
about what K separate calls cost (each op pays vmap's own overhead). A module is member-batched
when every module it reaches is: ``nn.Linear`` and torchrl's ``TanhModule`` (swapped for the
versions below in the population's copy), containers and activations that only route or map
elementwise (``_AS_THEY_ARE``), and classes that declare ``member_batched = True`` (the encoders
and losses in this project), a promise that their forward handles the member dim.
"""

from __future__ import annotations

import copy

import numpy as np
import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torch import nn
from torchrl.envs import EnvBase
from torchrl.modules import MLP, TanhModule

from intersad import keys
from intersad.fleet import FleetEnv, _FastBackend, step_backend
from intersad.systems import step_fields


def member_rows(x: torch.Tensor, k: int) -> torch.Tensor:
    """``x [..., d]`` as ``[K, rows, d]``: each member's rows (the leading dims member-major)."""
    return x.reshape(k, -1, x.shape[-1])


def member_linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
    """``F.linear``; with K members' weights stacked (``weight [K, out, in]``), member k's product on
    its rows of ``x`` (``member_rows``), as one batched matrix product."""
    if weight.dim() == 2:
        return F.linear(x, weight, bias)
    rows = member_rows(x, weight.shape[0])
    out = torch.bmm(rows, weight.mT) if bias is None else torch.baddbmm(bias.unsqueeze(1), rows, weight.mT)
    return out.reshape(*x.shape[:-1], weight.shape[1])


class _MemberLinear(nn.Linear):
    """``nn.Linear`` that also runs on stacked weights (``member_linear``)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return member_linear(x, self.weight, self.bias)


class _MemberTanh(TanhModule):
    """torchrl's ``TanhModule`` that also runs on stacked bounds ``[K, d]``."""

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        for in_key, out_key in zip(self.in_keys, self.out_keys):
            name = out_key if isinstance(out_key, str) else "_".join(out_key)
            low, high = getattr(self, f"{name}_low"), getattr(self, f"{name}_high")
            feature = tensordict.get(in_key).tanh()
            if self.clamp:
                eps = torch.finfo(feature.dtype).resolution
                feature = feature.clamp(-1 + eps, 1 - eps)
            if low.dim() > 1:  # [K, d]: each member's bounds on its rows
                rows = member_rows(feature, low.shape[0])
                feature = (low.unsqueeze(1) + (high - low).unsqueeze(1) * (rows + 1) / 2).reshape(feature.shape)
            else:
                feature = low + (high - low) * (feature + 1) / 2
            tensordict.set(out_key, feature)
        return tensordict


_SWAPPED = {nn.Linear: _MemberLinear, TanhModule: _MemberTanh}
# modules whose forward only routes tensors, or maps them elementwise: right on member-major rows
_AS_THEY_ARE = (nn.Sequential, nn.ModuleList, nn.ModuleDict, nn.Identity, nn.ReLU, nn.Tanh, nn.Sigmoid, nn.ELU,
                nn.LeakyReLU, nn.GELU, nn.SiLU, MLP, TensorDictModule, TensorDictSequential, TensorDictParams,
                _MemberLinear, _MemberTanh)


def _reachable(module: nn.Module):
    """``(module, parent)`` for every module ``module`` reaches, a torchrl loss's functional modules
    included (kept out of ``_modules``, in its ``__dict__``)."""
    seen, todo = set(), [(module, None)]
    while todo:
        m, parent = todo.pop()
        if id(m) in seen:
            continue
        seen.add(id(m))
        yield m, parent
        todo.extend((c, m) for c in m._modules.values() if c is not None)
        todo.extend((v, m) for v in vars(m).values() if isinstance(v, nn.Module))


def _member_batchable(module: nn.Module) -> bool:
    for m, parent in _reachable(module):
        kind = type(m)
        declared = getattr(kind, "member_batched", False)
        # an RNN is run by its member-batched parent (the recurrent sequence models step it by hand)
        rnn_of_declared = isinstance(m, nn.RNNBase) and getattr(type(parent), "member_batched", False)
        if not (kind in _SWAPPED or kind in _AS_THEY_ARE or declared or rnn_of_declared):
            return False
    return True


def _to_member_batched(module: nn.Module) -> None:
    """Swap (in place: ``module`` is the population's own copy) the layers ``_SWAPPED`` names."""
    for m, _ in _reachable(module):
        if type(m) in _SWAPPED:
            m.__class__ = _SWAPPED[type(m)]  # the same layer, parameters and all, with a member-aware forward


class StackedModules:
    """The same-architecture modules of K members, their parameters and buffers stacked on dim 0.

    Args:
        members: one ``{name: module}`` dict per member (e.g. policy, model loss, SEN loss). A
            tensor two of a member's modules share (the encoder inside both losses) stays one
            tensor in the stack, so an update through one module is seen by the other, as alone.

    ``call(name, td)`` runs member k's module on ``td[k]`` for every k at once: in one call on the
    stacked parameters where the module is member-batched (``batched[name]``), else under
    ``torch.vmap``. The members' own modules are not updated while the stack trains:
    ``write_back()`` copies the stack into them, ``pull()`` copies them into the stack (after a
    member's module was changed in place).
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
        self.batched = {name: _member_batchable(module) for name, module in self.template.items()}
        for name, module in self.template.items():
            _to_member_batched(module)  # also right under vmap, where the weights look unstacked
            if self.batched[name]:
                self.params[name].to_module(module)  # for good: the copy runs on the stack itself

    def parameters(self, name: str) -> list[nn.Parameter]:
        """The stacked parameters of module ``name``, in the order of member 0's ``parameters()``."""
        return [self._stacked_of[id(p)] for p in self.first[name].parameters()]

    def call(self, name: str, tensordict: TensorDictBase) -> TensorDictBase:
        module = self.template[name]
        if self.batched[name]:
            return module(tensordict)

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

    def reset(self, systems, slots, states):  # a member reset on its own (the population resets all at once)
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
        threads = first._sim.nthread if nthread is None else int(nthread)
        self._sim = _FastBackend(first.body, first.layout, models, first.n_sub_steps, K * B, threads)
        self._offsets = [sum(m.num_systems for m in members[:k]) for k in range(K)]  # member k's systems' first index
        self._system0 = torch.tensor(self._offsets).unsqueeze(-1)
        self._system_ids = torch.cat([m.system_ids for m in members])
        self._labels = torch.cat([m.labels for m in members])
        self._slots, self._steps, self._unstable = (torch.stack([getattr(m, a) for m in members])
                                                    for a in ("_slots", "_steps", "_unstable"))
        for k, m in enumerate(members):
            m._sim = _MemberSlots(self._sim, k * B, self._offsets[k], B)
            # views of this env's rows: a member's own reset and this env's step update the same tensors
            m._slots, m._steps, m._unstable = self._slots[k], self._steps[k], self._unstable[k]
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
            slots, chosen = m._choose(None if mask is None else mask[k])
            plans.append((slots, chosen, m._initial_states(chosen.numpy())))
        B = self.num_probe  # member k's systems and slots, as indices of the shared batch
        shared = [(chosen.numpy() + self._offsets[k], slots.numpy() + k * B, states)
                  for k, (slots, chosen, states) in zip(resetting, plans)]
        clean = self._sim.reset(*(np.concatenate(column) for column in zip(*shared)))
        outs, at = {}, 0
        for k, (slots, chosen, _) in zip(resetting, plans):
            n = len(slots)
            outs[k] = self.members[k]._restarted(slots, chosen, torch.from_numpy(clean[at:at + n]))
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
                m._check_action(action[k])  # names the member's systems
        K, B = self.batch_size
        obs, reward, unstable = (x.unflatten(0, (K, B)) for x in step_backend(self._sim, action.flatten(0, 1)))
        # what a member draws, it draws from its own generators, in the order it draws them alone
        for k, m in enumerate(self.members):
            if m.reward_anomaly is not None:
                reward[k] = m.reward_anomaly(reward[k], m._slots, m._steps, m._generator)
        self._steps += 1
        self._unstable |= unstable
        obs = torch.stack([m._observed(o) for m, o in zip(self.members, obs)])
        systems = self._slots + self._system0
        fields = step_fields(obs, reward, self._steps, self.horizon, self._system_ids[systems], self._labels[systems],
                             self._unstable)
        return TensorDict(fields, batch_size=self.batch_size, device=self.device)
