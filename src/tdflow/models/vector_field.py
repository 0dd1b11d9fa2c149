"""The U-Net-style MLP vector field of paper §7.1.

``v(x_t, t | c)`` where ``c`` is the conditioning vector (normalised ``s``, ``a`` and optionally ``z``).
- time: sinusoidal(256) -> MLP(256, 256) with mish;
- condition: MLP(widths) with mish;
- every block is a FiLM-modulated residual MLP block on a *non-affine* LayerNorm,
  ``h = LN(h) * (1 + scale) + shift``, with ``(scale, shift)`` a linear map of
  ``concat(time_emb, cond_emb)``;
- encoder stages ``widths`` and a mirrored decoder whose blocks take ``concat(h, skip)`` (U-Net skips).

Speed: the FiLM map is linear in ``concat(time_emb, cond_emb)``, so it splits into a time part and a
condition part. ``encode(cond)`` computes the condition part once; an ODE solve that evaluates the net
20 times on the same condition then pays for it once (the dominant cost of TD²-CFM's bootstrap).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from tdflow.configbase import ranged
from tdflow.models.activations import Mish
from tdflow.models.embeddings import TimeEmbedding, mlp


@dataclass(frozen=True)
class NetConfig:
    """Network sizes. Defaults are the single-policy paper values (Table 5). The widths are non-empty tuples of
    positive ints; the ranges are checked when ``tdflow.train`` starts (``validation``), not here."""

    widths: tuple[int, ...] = (512, 512, 512)
    """Block widths of the encoder stages (mirrored in the decoder)."""
    cond_widths: tuple[int, ...] = (512, 512, 512)
    """Widths of the conditioning-encoder MLP."""
    time_freq_dim: int = ranged(256)
    """Sinusoidal time-embedding dimension (even: ``validation`` checks it)."""
    time_widths: tuple[int, ...] = (256, 256)
    """Time-embedding MLP widths."""
    x_fourier: int = ranged(0, lo=0)
    """Random Fourier features of the state input ``x_t`` (vector fields only): 0 = the paper's linear input
    layer; ``m > 0`` feeds ``[x, sin(2 pi x B), cos(2 pi x B)]`` with a fixed ``B ~ N(0, x_fourier_scale^2)`` of
    shape ``(d, m)`` (Tancik et al. 2020: an MLP on raw low-dimensional coordinates is slow to fit sharp,
    thin structure, e.g. a policy's path through a maze)."""
    x_fourier_scale: float = ranged(1.0, lo=0.0, lo_open=True)
    """Standard deviation of the frequencies ``B``, in cycles per unit of the normalised state."""


class FiLMBlock(nn.Module):
    """Residual block ``x -> Linear -> FiLM(LN) -> act -> Linear`` plus a (projected) skip.

    The FiLM parameters come from ``film_cond`` ``(B, 2 * out)``, precomputed by the caller.
    """

    def __init__(self, in_dim: int, out_dim: int, act: type[nn.Module] = Mish):
        super().__init__()
        self.lin1 = nn.Linear(in_dim, out_dim)
        self.lin2 = nn.Linear(out_dim, out_dim)
        self.act = act()
        self.skip = nn.Identity() if in_dim == out_dim else nn.Linear(in_dim, out_dim, bias=False)
        self.out_dim = out_dim

    def forward(self, x: torch.Tensor, film: torch.Tensor) -> torch.Tensor:
        # ``film`` holds ``(1 + scale, shift)``: the +1 is folded into the encoded condition once per
        # solve, so FiLM is one fused multiply-add here instead of three elementwise passes.
        scale1, shift = film.chunk(2, dim=-1)
        h = torch.addcmul(shift, F.layer_norm(self.lin1(x), (self.out_dim,)), scale1)
        return self.lin2(self.act(h)) + self.skip(x)


class VectorField(nn.Module):
    """U-Net MLP ``v(x, t | c)``: ``(B, d), (B,), (B, cond_dim) -> (B, d)``."""

    film_offset: torch.Tensor  # buffer
    x_freqs: torch.Tensor  # buffer, with cfg.x_fourier > 0

    def __init__(self, state_dim: int, cond_dim: int, cfg: NetConfig = NetConfig()):
        super().__init__()
        self.state_dim, self.cond_dim, self.cfg = state_dim, cond_dim, cfg
        w = list(cfg.widths)
        self.time = TimeEmbedding(cfg.time_freq_dim, cfg.time_widths)
        self.cond = mlp([cond_dim, *cfg.cond_widths])
        in_dim = state_dim
        if cfg.x_fourier > 0:
            # Fixed (not trained), drawn from the module's RNG stream so a seed fixes it; saved with the weights.
            self.register_buffer("x_freqs", torch.randn(state_dim, cfg.x_fourier) * cfg.x_fourier_scale)
            in_dim += 2 * cfg.x_fourier
        self.inp = nn.Linear(in_dim, w[0])
        self.down = nn.ModuleList([FiLMBlock(a, b) for a, b in zip([w[0], *w[:-1]], w)])
        self.up = nn.ModuleList([FiLMBlock(2 * b, a) for a, b in zip([w[0], *w[:-1]][::-1], w[::-1])])
        blocks = [*self.down, *self.up]
        self._film_sizes = [2 * b.out_dim for b in blocks]
        total = sum(self._film_sizes)
        # One linear map to all blocks' FiLM parameters, split into its time and condition parts.
        self.film_t = nn.Linear(self.time.out_dim, total)
        self.film_c = nn.Linear(cfg.cond_widths[-1], total, bias=False)
        self.out = nn.Linear(w[0], state_dim)
        for lin in (self.film_t, self.film_c):
            nn.init.zeros_(lin.weight)  # start every block as an un-modulated LayerNorm
        nn.init.zeros_(self.film_t.bias)
        # 1 on every block's scale half, 0 on its shift half: encode() adds it once, so the blocks get
        # ``1 + scale`` directly. Not a parameter and not saved (checkpoints are unchanged).
        offset = torch.cat([torch.cat([torch.ones(n // 2), torch.zeros(n // 2)]) for n in self._film_sizes])
        self.register_buffer("film_offset", offset, persistent=False)

    def input_features(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, d) -> (B, d)``, or ``(B, d + 2m)`` with :attr:`NetConfig.x_fourier` ``= m``."""
        if self.cfg.x_fourier <= 0:
            return x
        proj = (2.0 * torch.pi) * (x @ self.x_freqs.to(x.dtype))
        return torch.cat([x, torch.sin(proj), torch.cos(proj)], dim=-1)

    def encode(self, cond: torch.Tensor) -> torch.Tensor:
        """Everything in the FiLM parameters but the time term, ``(B, cond_dim) -> (B, total_film)``:
        ``film_c(cond_emb) + film_t.bias + offset`` (offset = the 1 of ``1 + scale``); reusable across t.

        It stays in the dtype of ``film_c``'s output (bf16 under autocast), so the per-evaluation
        ``addmm`` in :meth:`forward` does not re-cast a ``(B, total_film)`` tensor each time.
        """
        enc = self.film_c(self.cond(cond))
        return enc + (self.film_t.bias + self.film_offset).to(enc.dtype)

    def forward(
        self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor | None = None,
        encoded: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Velocity (or noise prediction) at ``x`` ``(B, d)``, times ``t`` ``(B,)``.

        Pass either the raw ``cond`` ``(B, cond_dim)`` or ``encoded = self.encode(cond)``.
        """
        if encoded is None:
            if cond is None:
                raise TypeError("VectorField.forward: pass cond or encoded")
            encoded = self.encode(cond)
        # One addmm for the time part on top of the encoded rest (no separate bias broadcast and add of
        # a (B, total_film) tensor, which were ~20% of a paper-size bootstrap integration).
        # Everything in encoded's dtype: no-ops in fp32 and for a bf16 copy of the net; under autocast a
        # cast of film_t's weight (small next to the (B, total_film) tensor it saves re-casting).
        dt = encoded.dtype
        film = torch.addmm(encoded, self.time(t).to(dt), self.film_t.weight.t().to(dt))
        film = film.split(self._film_sizes, dim=-1)
        h = self.inp(self.input_features(x))
        skips = []
        for i, blk in enumerate(self.down):
            h = blk(h, film[i])
            skips.append(h)
        for j, blk in enumerate(self.up):
            h = blk(torch.cat([h, skips.pop()], dim=-1), film[len(self.down) + j])
        return self.out(h)
