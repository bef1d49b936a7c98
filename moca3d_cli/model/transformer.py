"""Pre-norm transformer: an encoder over the image tokens and a decoder whose image tokens
attend to the 9 box tokens. Batch-first (B, N, C) inside, so tokens are a free view of the
channels-last feature map and no layer transposes its input.

Attention runs on the nn.MultiheadAttention parameters (the reference's state-dict names) through
`scaled_dot_product_attention` when no attention dropout is drawn. Training with attention dropout
takes an explicit softmax (PyTorch's CPU flash kernel has no dropout and its fallback adds
all-masked-row checks on every score): the mask is folded into the score GEMM and the dropout keep
mask is drawn from 16-bit random integers, two per 32-bit draw.
"""

from __future__ import annotations

import copy
import math
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

_ACTIVATIONS = {"relu": F.relu, "gelu": F.gelu}
_RANDOM_LEVELS = 1 << 16  # the keep mask compares 16-bit uniform integers against a threshold


def patch_padding_mask(padding_mask: torch.Tensor, grid_hw: tuple[int, int]) -> torch.Tensor:
    """(B, S, S) bool pixels -> (B, H·W) bool tokens: a token is padding iff its whole patch is."""
    H, W = grid_hw
    S_h, S_w = padding_mask.shape[-2:]
    kernel = (S_h // H, S_w // W)
    ratio = F.avg_pool2d(padding_mask[:, None].float(), kernel_size=kernel, stride=kernel, ceil_mode=True)
    return (ratio == 1.0).flatten(1)


def guard_key_padding(key_padding_mask: torch.Tensor) -> torch.Tensor:
    """A sample whose every key is masked would get a NaN softmax; it attends to all keys instead."""
    return key_padding_mask & ~key_padding_mask.all(dim=1, keepdim=True)


def keep_mask(shape, p: float, device) -> torch.Tensor:
    """Bool tensor, each element True with probability 1 − p (to 1/65536: p is rounded to a
    multiple of 2⁻¹⁶, e.g. 0.15 → 0.149994). Two 16-bit draws per 32-bit random number: about half
    the time of `bernoulli_` on a CPU."""
    n = math.prod(shape)
    bits = torch.empty((n + 1) // 2, dtype=torch.int32, device=device).random_(-(1 << 31), (1 << 31) - 1)
    threshold = round(p * _RANDOM_LEVELS) - _RANDOM_LEVELS // 2
    return (bits.view(torch.int16)[:n] >= threshold).view(shape)


def dropout(x: torch.Tensor, p: float, training: bool, rescale: bool = True) -> torch.Tensor:
    """Inverted dropout as F.dropout, with the cheaper keep mask, multiplied in as bool (no float
    mask tensor; autograd keeps one byte per element). `rescale=False` leaves the 1/(1 − p) to the
    caller, for attention weights where it is cheaper on the (N, d) output than on the (N, N) weights."""
    if not training or p == 0.0:
        return x
    if p == 1.0:
        return x * 0.0
    kept = x * keep_mask(x.shape, p, x.device)
    return kept * (1.0 / (1.0 - p)) if rescale else kept


class Dropout(nn.Dropout):
    """nn.Dropout (same repr, no parameters) drawing its mask with `keep_mask`. `residual` and
    `linear` fold the 1/(1 − p) into the operation that follows, one pass over the tensor fewer."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return dropout(x, self.p, self.training)

    def residual(self, x: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        """x + dropout(h)."""
        if not self.training or self.p == 0.0:
            return x + h
        return x.add(dropout(h, self.p, True, rescale=False), alpha=1.0 / (1.0 - self.p))

    def linear(self, layer: nn.Linear, h: torch.Tensor) -> torch.Tensor:
        """layer(dropout(h)), the scale on the (out × in) weight instead of on h."""
        if not self.training or self.p == 0.0:
            return layer(h)
        return F.linear(dropout(h, self.p, True, rescale=False), layer.weight * (1.0 / (1.0 - self.p)), layer.bias)


def key_bias(key_padding_mask: torch.Tensor | None, dtype) -> torch.Tensor | None:
    """(B, N) bool (True = padding) -> (B, 1, 1, N) additive score bias (0 or −inf), or None."""
    if key_padding_mask is None:
        return None
    zero = torch.zeros(key_padding_mask.shape, dtype=dtype, device=key_padding_mask.device)
    return zero.masked_fill_(key_padding_mask, float("-inf"))[:, None, None, :]


class Keys(NamedTuple):
    """The keys of the image self-attention: `index` (B, K) of the tokens each sample attends to
    (None: all N), `bias` (B, 1, 1, K) additive score bias (0 or −inf; None: no mask)."""

    index: torch.Tensor | None
    bias: torch.Tensor | None


def compact_keys(key_padding_mask: torch.Tensor, dtype) -> Keys:
    """(B, N) bool (True = padding or masked) -> the kept keys gathered to the front, K = the batch's
    largest kept count. Dropped keys only ever get weight exp(−inf) = 0, so leaving them out of
    the projections and the N×K score matrices changes no output; with letterbox padding and token
    masking that is a good share of the keys."""
    N = key_padding_mask.shape[1]
    K = int((~key_padding_mask).sum(dim=1).max())
    if K == N:
        return Keys(None, key_bias(key_padding_mask, dtype))
    index = torch.argsort(key_padding_mask.to(torch.uint8), dim=1, stable=True)[:, :K]  # kept first, in order
    return Keys(index, key_bias(key_padding_mask.gather(1, index), dtype))


def _heads(x: torch.Tensor, nhead: int) -> torch.Tensor:
    B, N, C = x.shape
    return x.view(B, N, nhead, C // nhead).transpose(1, 2)          # (B, h, N, d), a view


def _few_keys_attention(attn: nn.MultiheadAttention, x: torch.Tensor, ctx: torch.Tensor) -> torch.Tensor:
    """Attention from many queries x (B, N, C) to a few unmasked keys ctx (B, M, C), h·M < C (the 9
    box tokens): the query projection is folded into the keys and the output projection into the
    values, so each query costs two (C × h·M) products instead of two (C × C) ones."""
    B, N, C = x.shape
    M, h = ctx.shape[1], attn.num_heads
    d = C // h
    w, b = attn.in_proj_weight, attn.in_proj_bias
    k = F.linear(ctx, w[C:2 * C], b[C:2 * C]).view(B, M, h, d) * (1.0 / math.sqrt(d))
    v = F.linear(ctx, w[2 * C:], b[2 * C:]).view(B, M, h, d)
    # score[n, (h, m)] = (x W_q,hᵀ + b_q,h) · k_hm = x · (W_q,hᵀ k_hm) + b_q,h · k_hm
    k_in = torch.einsum("bmhd,hdc->bhmc", k, w[:C].view(h, d, C)).reshape(B, h * M, C)
    k_bias = torch.einsum("bmhd,hd->bhm", k, b[:C].view(h, d)).reshape(B, 1, h * M)
    weights = torch.baddbmm(k_bias, x, k_in.transpose(1, 2)).view(B, N, h, M).softmax(dim=-1)
    p = attn.dropout if attn.training else 0.0
    weights = dropout(weights, p, p > 0.0).view(B, N, h * M)
    # out[n] = Σ_h (weights_h v_h) W_o,hᵀ + b_o = weights · (v W_o,hᵀ) + b_o
    v_out = torch.einsum("bmhd,chd->bhmc", v, attn.out_proj.weight.view(C, h, d)).reshape(B, h * M, C)
    return torch.baddbmm(attn.out_proj.bias, weights, v_out)


def attention(attn: nn.MultiheadAttention, q_in: torch.Tensor, k_in: torch.Tensor, v_in: torch.Tensor,
              keys: Keys | None = None) -> torch.Tensor:
    """nn.MultiheadAttention's computation, batch-first (B, N, C), on the keys `keys` selects (from
    `compact_keys`; None: all, unmasked). Dropout on the attention weights with p = attn.dropout in training."""
    C, h = attn.embed_dim, attn.num_heads
    bias = None if keys is None else keys.bias
    if keys is not None and keys.index is not None:
        # Advanced indexing copies whole C-rows: half the time of gather with an index expanded over C.
        rows = torch.arange(len(keys.index), device=keys.index.device)[:, None]
        k_in, v_in = k_in[rows, keys.index], v_in[rows, keys.index]
    if bias is None and k_in is v_in and h * k_in.shape[1] < C and q_in.shape[1] > k_in.shape[1]:
        return _few_keys_attention(attn, q_in, k_in)
    w, b = attn.in_proj_weight, attn.in_proj_bias
    if q_in is k_in:  # self-attention: q and k share their input, one GEMM for both
        q, k = F.linear(q_in, w[:2 * C], b[:2 * C]).split(C, dim=-1)
    else:
        q, k = F.linear(q_in, w[:C], b[:C]), F.linear(k_in, w[C:2 * C], b[C:2 * C])
    v = F.linear(v_in, w[2 * C:], b[2 * C:])
    q, k, v = _heads(q, h), _heads(k, h), _heads(v, h)
    if bias is not None and bias.dtype != q.dtype:
        bias = bias.to(q.dtype)  # autocast: SDPA takes a float mask only in the query's dtype
    p = attn.dropout if attn.training else 0.0
    if p == 0.0:
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=bias)
    else:
        # Scale folded into q (N·d, not N·N, multiplies); bias (if any) into the score GEMM.
        q = q * (1.0 / math.sqrt(q.shape[-1]))
        kt = k.transpose(-2, -1)
        B, _, N, d = q.shape
        if bias is None:
            scores = q @ kt
        else:
            # The bias broadcasts over the query rows inside the GEMM: no (B·h, N, Nk) bias tensor.
            scores = torch.baddbmm(bias.expand(B, h, 1, -1).reshape(B * h, 1, -1), q.reshape(B * h, N, d),
                                   kt.reshape(B * h, d, -1)).view(B, h, N, -1)
        out = (dropout(scores.softmax(dim=-1), p, True, rescale=False) @ v) * (1.0 / (1.0 - p))
    B, _, N, _ = out.shape
    return attn.out_proj(out.transpose(1, 2).reshape(B, N, C))


class TransformerEncoderLayer(nn.Module):
    def __init__(self, d_model: int, nhead: int, dim_feedforward: int, dropout: float, activation: str):
        super().__init__()
        self.self_attn = nn.MultiheadAttention(d_model, nhead, dropout=dropout)
        self.linear1 = nn.Linear(d_model, dim_feedforward)
        self.dropout = Dropout(dropout)
        self.linear2 = nn.Linear(dim_feedforward, d_model)
        self.norm1 = nn.LayerNorm(d_model)
        self.norm2 = nn.LayerNorm(d_model)
        self.dropout1 = Dropout(dropout)
        self.dropout2 = Dropout(dropout)
        self.activation = _ACTIVATIONS[activation]

    def forward(self, x, keys=None, pos=None):
        """x (B, N, C), keys from `compact_keys`, pos (1 or B, N, C)."""
        h = self.norm1(x)
        qk = h + pos
        x = self.dropout1.residual(x, attention(self.self_attn, qk, qk, h, keys))
        h = self.dropout.linear(self.linear2, self.activation(self.linear1(self.norm2(x))))
        return self.dropout2.residual(x, h)


class TransformerDecoderLayer(nn.Module):
    """Self-attention over image tokens (masked like the encoder), then cross-attention from the
    image tokens (with PE) to the box tokens (no PE, no mask); the box tokens are not updated."""

    def __init__(self, d_model: int, nhead: int, dim_feedforward: int, dropout: float, activation: str):
        super().__init__()
        self.self_attn = nn.MultiheadAttention(d_model, nhead, dropout=dropout)
        self.cross_attn = nn.MultiheadAttention(d_model, nhead, dropout=dropout)
        self.linear1 = nn.Linear(d_model, dim_feedforward)
        self.dropout = Dropout(dropout)
        self.linear2 = nn.Linear(dim_feedforward, d_model)
        self.norm1 = nn.LayerNorm(d_model)
        self.norm2 = nn.LayerNorm(d_model)
        self.norm3 = nn.LayerNorm(d_model)
        self.dropout1 = Dropout(dropout)
        self.dropout2 = Dropout(dropout)
        self.dropout3 = Dropout(dropout)
        self.activation = _ACTIVATIONS[activation]

    def forward(self, x, box_tokens, keys=None, pos=None):
        """x (B, N, C), box_tokens (B, 9, C)."""
        h = self.norm1(x)
        qk = h + pos
        x = self.dropout1.residual(x, attention(self.self_attn, qk, qk, h, keys))
        x = self.dropout2.residual(x, attention(self.cross_attn, self.norm2(x) + pos, box_tokens, box_tokens))
        h = self.dropout.linear(self.linear2, self.activation(self.linear1(self.norm3(x))))
        return self.dropout3.residual(x, h)


class TransformerEncoder(nn.Module):
    """No final norm. Layers are deep copies of one, so they start from identical weights (DETR)."""

    def __init__(self, layer: TransformerEncoderLayer, num_layers: int):
        super().__init__()
        self.layers = nn.ModuleList(copy.deepcopy(layer) for _ in range(num_layers))

    def forward(self, x, keys=None, pos=None):
        for layer in self.layers:
            x = layer(x, keys=keys, pos=pos)
        return x


class TransformerDecoder(nn.Module):
    def __init__(self, layer: TransformerDecoderLayer, num_layers: int):
        super().__init__()
        self.layers = nn.ModuleList(copy.deepcopy(layer) for _ in range(num_layers))

    def forward(self, x, box_tokens, keys=None, pos=None):
        for layer in self.layers:
            x = layer(x, box_tokens, keys=keys, pos=pos)
        return x
