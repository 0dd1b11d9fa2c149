"""FB networks: the forward ensemble F(s, a, z), the backward map B(s) and the actor pi(s, z).

Layouts (our reading of the FB networks of Touati et al. 2023 / Pirotta et al. 2024; docs/fb.md):

* every input branch is ``Linear -> LayerNorm -> tanh -> Linear -> ReLU`` (the "ntanh" embedding
  layer of the FB code line), which keeps the first features bounded whatever the input scale;
* ``F_k(s, a, z) = trunk_k([phi_k(s, a), psi_k(s, z)])``, ``trunk = Linear -> ReLU -> Linear(d)``,
  for ``k = 1..num_forward`` fully independent heads (branches included), evaluated with one batched
  matmul per layer;
* ``B(s) = sqrt(d) * b(s) / ||b(s)||`` with ``b = Linear -> LN -> tanh -> [Linear -> ReLU]* -> Linear(d)``;
* ``pi(s, z) = tanh(trunk([phi(s), psi(s, z)]))``.

All networks take *normalised* observations; :class:`tdflow.fb.model.FBModel` does the normalisation.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F_
from torch import nn

from tdflow.models.ensemble import EnsembleLinear


class EnsembleLayerNorm(nn.Module):
    """LayerNorm over the last dim with a separate affine per ensemble member: ``(n, B, o)``."""

    def __init__(self, n: int, features: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.ones(n, 1, features))
        self.bias = nn.Parameter(torch.zeros(n, 1, features))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F_.layer_norm(x, x.shape[-1:]) * self.weight.to(x.dtype) + self.bias.to(x.dtype)


class Embedding(nn.Module):
    """Input branch ``Linear -> LN -> tanh -> Linear -> ReLU``, n members: ``(n, B, i) -> (n, B, o)``."""

    def __init__(self, n: int, in_features: int, hidden: int, out_features: int) -> None:
        super().__init__()
        self.l1 = EnsembleLinear(n, in_features, hidden)
        self.ln = EnsembleLayerNorm(n, hidden)
        self.l2 = EnsembleLinear(n, hidden, out_features)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.relu(self.l2(torch.tanh(self.ln(self.l1(x)))))


class Trunk(nn.Module):
    """``Linear -> ReLU -> Linear`` for ``n`` members: ``(n, B, i) -> (n, B, o)``."""

    def __init__(self, n: int, in_features: int, hidden: int, out_features: int) -> None:
        super().__init__()
        self.l1 = EnsembleLinear(n, in_features, hidden)
        self.l2 = EnsembleLinear(n, hidden, out_features)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.l2(torch.relu(self.l1(x)))


class ForwardEnsemble(nn.Module):
    """``F_k(s_n, a, z) in R^d``, ``k = 1..n``: obs_n ``(B, ds)``, action ``(B, da)``, z ``(B, d)``.

    Returns ``(n, B, d)``.
    """

    def __init__(self, obs_dim: int, action_dim: int, z_dim: int, hidden: int, feature: int,
                 n: int = 2) -> None:
        super().__init__()
        self.n = n
        self.phi_sa = Embedding(n, obs_dim + action_dim, hidden, feature)
        self.psi_sz = Embedding(n, obs_dim + z_dim, hidden, feature)
        self.trunk = Trunk(n, 2 * feature, hidden, z_dim)

    def forward(self, obs_n: torch.Tensor, action: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        sa = torch.cat([obs_n, action], -1).unsqueeze(0).expand(self.n, -1, -1)
        sz = torch.cat([obs_n, z], -1).unsqueeze(0).expand(self.n, -1, -1)
        return self.trunk(torch.cat([self.phi_sa(sa), self.psi_sz(sz)], -1))


class BackwardNet(nn.Module):
    """``B(s_n) = sqrt(d) * b(s_n) / ||b(s_n)||``: obs_n ``(B, ds)`` -> ``(B, d)``, ``||B|| = sqrt(d)``."""

    def __init__(self, obs_dim: int, z_dim: int, hidden: tuple[int, ...]) -> None:
        super().__init__()
        self.z_dim = z_dim
        self.l1 = nn.Linear(obs_dim, hidden[0])
        self.ln = nn.LayerNorm(hidden[0])
        layers: list[nn.Module] = []
        for i in range(1, len(hidden)):
            layers += [nn.Linear(hidden[i - 1], hidden[i]), nn.ReLU()]
        layers.append(nn.Linear(hidden[-1], z_dim))
        self.rest = nn.Sequential(*layers)

    def forward(self, obs_n: torch.Tensor) -> torch.Tensor:
        b = self.rest(torch.tanh(self.ln(self.l1(obs_n))))
        return math.sqrt(self.z_dim) * F_.normalize(b.float(), dim=-1)


class Actor(nn.Module):
    """``pi(s_n, z) = tanh(trunk([phi(s_n), psi(s_n, z)]))``: ``(B, ds)``, ``(B, d)`` -> ``(B, da)``."""

    def __init__(self, obs_dim: int, action_dim: int, z_dim: int, hidden: int, feature: int) -> None:
        super().__init__()
        self.phi_s = Embedding(1, obs_dim, hidden, feature)
        self.psi_sz = Embedding(1, obs_dim + z_dim, hidden, feature)
        self.trunk = Trunk(1, 2 * feature, hidden, action_dim)

    def forward(self, obs_n: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        h = torch.cat([self.phi_s(obs_n[None]), self.psi_sz(torch.cat([obs_n, z], -1)[None])], -1)
        return torch.tanh(self.trunk(h)[0].float())
