"""Network stacking: K same-architecture modules run as one call over their stacked parameters.

Population training (``intersad.population``, ``intersad.training.train_population``) trains K
members as one batch; this is its network half, on a floor of its own (torch, tensordict and
torchrl's modules only) so that a component's network may run on stacked weights too
(``components/encoders.py``).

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

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torch import nn
from torch._C._functorch import is_batchedtensor
from torchrl.modules import MLP, TanhModule


def is_vmapped(tensor: torch.Tensor) -> bool:
    """Whether ``tensor`` is a batched tensor of ``torch.vmap`` (a stacked parameter seen from inside
    the vmapped call). torch has no public test for it: the one use of ``torch._C`` in the project."""
    return is_batchedtensor(tensor)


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
        todo.extend((c, m) for c in m.children())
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


class SingleModules:
    """One member's own modules, called as they are: ``StackedModules``'s interface for a population
    of one, so that a training loop has one path for any K."""

    def __init__(self, modules: dict[str, nn.Module]):
        self.modules = modules

    def parameters(self, name: str) -> list[nn.Parameter]:
        return list(self.modules[name].parameters())

    def call(self, name: str, tensordict: TensorDictBase) -> TensorDictBase:
        return self.modules[name](tensordict)

    def clip_grad_norm_(self, params, max_norm: float) -> torch.Tensor:
        return torch.nn.utils.clip_grad_norm_(params, max_norm)

    def write_back(self) -> None:
        """Nothing to copy: the modules are the member's own."""

    def pull(self) -> None:
        """Nothing to copy: the modules are the member's own."""

    def optimizer_state(self, optimizer: torch.optim.Optimizer, k: int) -> dict:
        return optimizer.state_dict()

    def load_optimizer_states(self, optimizer: torch.optim.Optimizer, states: list[dict]) -> None:
        optimizer.load_state_dict(states[0])
