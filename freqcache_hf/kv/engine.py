"""Partial prefill over the stock decoder submodules: only the recomputed positions go through
the language model; reused positions bring their K/V from the previous step.

One step, for prompt positions 0 .. L-2 (the last prompt token is left to the stock ``generate``,
which computes its logits and decodes as usual from the cache this engine fills):

1. ``gather_history``: every reused position takes its K/V from its source position in the
   previous step's prompt, keys re-rotated by the change of M-RoPE position; then
   ``place_stored`` writes the images taken from the session's frame store, keys rotated from
   the positions they were computed at.
2. ``partial_prefill``: the recomputed positions run through every decoder layer — layer norm,
   Q/K/V projections, RoPE, attention rows over the whole buffer under an explicit causal mask,
   o_proj and the MLP — and scatter their fresh K/V into the buffer. Reused positions cost
   nothing here. In the last layer only K/V are needed (nothing reads that layer's output for
   these positions), so its attention and MLP are skipped, for full and partial prefill alike.

3. the blend (the cache setting ``blend_share``: ``blend_first_layer``, ``most_deviating``,
   ``blend_rest``): reused K/V computed in another prompt's
   context corrected as CacheBlend does (Yao et al. 2024). Those positions run through the first
   layer beside the recomputed ones, so their second layer's K/V are this prompt's; the share of
   them whose second-layer K/V moved most go through every later layer as well.

``run_layers`` is that layer loop; InternVLA-N1's latent pass calls it with the last layer in, on
a few positions appended to a cached sequence.

The attention is torch's SDPA with that mask, whatever the model's own attention (a
FlashAttention kernel cannot express which rows see which positions); the stock decode keeps the
model's. Nothing here imports Transformers: the model-specific rotary embedding comes in as a
function ``rotary(like, positions) -> (cos, sin)`` (see ``freqcache_hf.models.backends``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import torch
import torch.nn.functional as F

from freqcache_hf.kv.rope import rotate

KV = list[tuple[torch.Tensor, torch.Tensor]]
Rotary = Callable[[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]]


class Decoder(NamedTuple):
    """What the engine runs positions through: the stock language model (its ``layers`` and
    final ``norm``) and its M-RoPE, ``rotary(like, positions) -> (cos, sin)``."""

    text_model: torch.nn.Module
    rotary: Rotary


def gather_history(
    history: KV,
    history_positions: torch.Tensor,
    positions: torch.Tensor,
    source: torch.Tensor,
    rotary: Rotary,
) -> KV:
    """Fresh K/V buffers for this step's prefill positions, filled where ``source >= 0``.

    Args:
        history: per layer, (keys, values) ``(1, kv_heads, L_prev, head_dim)`` of the last prompt.
        history_positions: ``(3, L_prev)`` M-RoPE positions of the last prompt.
        positions: ``(3, L)`` M-RoPE positions of this step's prefill positions.
        source: ``(L,)`` index of each position's source in the last prompt, -1 to recompute.
        rotary: the model's M-RoPE, ``rotary(like, positions) -> (cos, sin)`` (used on position
            changes, to build rotations).

    Returns:
        Per layer, new (keys, values) ``(1, kv_heads, L, head_dim)``; entries at recomputed
        positions are left uninitialised for ``partial_prefill`` to fill.
    """
    length = source.shape[0]
    # The leading run of unmoved positions that reuse themselves (the exact prefix): a plain copy.
    same = source == torch.arange(length, device=source.device)
    span = min(length, history_positions.shape[1])
    same[:span] &= (positions[:, :span] == history_positions[:, :span].to(positions.device)).all(dim=0)
    same[span:] = False
    head = int(same.long().cumprod(0).sum())

    reused = head + torch.nonzero(source[head:] >= 0).flatten()
    src = source[reused]
    delta = positions[:, reused] - history_positions[:, src].to(positions.device)
    moved = (delta != 0).any(dim=0)
    moved_dst, moved_src = reused[moved], src[moved]
    kept_dst, kept_src = reused[~moved], src[~moved]

    buffers: KV = []
    cos = sin = None
    for keys_prev, values_prev in history:
        batch, heads, _, head_dim = keys_prev.shape
        keys = keys_prev.new_empty(batch, heads, length, head_dim)
        values = values_prev.new_empty(batch, heads, length, head_dim)
        keys[:, :, :head] = keys_prev[:, :, :head]
        values[:, :, :head] = values_prev[:, :, :head]
        keys[:, :, kept_dst] = keys_prev[:, :, kept_src]
        values[:, :, reused] = values_prev[:, :, src]  # values carry no position
        if moved_dst.numel():
            if cos is None:
                cos, sin = rotary(keys_prev, delta[:, moved])
            keys[:, :, moved_dst] = rotate(keys_prev[:, :, moved_src], cos, sin)
        buffers.append((keys, values))
    return buffers


def empty_buffers(text_model: torch.nn.Module, length: int, like: torch.Tensor) -> KV:
    """Uninitialised K/V buffers for a full prefill of ``length`` positions."""
    attn = text_model.layers[0].self_attn
    shape = (1, attn.config.num_key_value_heads, length, attn.head_dim)
    return [(like.new_empty(shape), like.new_empty(shape)) for _ in text_model.layers]


def extended_buffers(kv: KV, n_new: int) -> KV:
    """Copies of ``kv`` (per layer ``(1, kv_heads, L, head_dim)``) with room for ``n_new`` more
    positions after them, uninitialised, for a few positions run on top of a cached sequence."""
    return [(torch.cat([k, k.new_empty(*k.shape[:2], n_new, k.shape[3])], 2),
             torch.cat([v, v.new_empty(*v.shape[:2], n_new, v.shape[3])], 2)) for k, v in kv]  # fmt: skip


def causal_mask(recompute: torch.Tensor, length: int) -> torch.Tensor:
    """``(1, 1, R, L)`` boolean mask letting the query at prompt index q see every index <= q."""
    return (torch.arange(length, device=recompute.device)[None, :] <= recompute[:, None])[None, None]


def attend(
    query: torch.Tensor, keys: torch.Tensor, values: torch.Tensor, allowed: torch.Tensor, scale: float | None = None
) -> torch.Tensor:
    """SDPA of ``(1, heads, R, d)`` queries over ``(1, kv_heads, L, d)`` keys and values (grouped
    query heads share a key head) under a boolean mask, scores scaled by ``scale`` (the layer's
    own; 1/sqrt(d) when None); ``(1, R, heads * d)`` out."""
    groups = query.shape[1] // keys.shape[1]
    keys, values = keys.repeat_interleave(groups, dim=1), values.repeat_interleave(groups, dim=1)
    scale = query.shape[-1] ** -0.5 if scale is None else scale
    output = F.scaled_dot_product_attention(query, keys, values, attn_mask=allowed, scale=scale)
    return output.transpose(1, 2).reshape(1, query.shape[2], -1)


def place_stored(
    buffers: KV, start: int, stored: KV, stored_positions: torch.Tensor, positions: torch.Tensor, rotary: Rotary
) -> None:
    """Write an image's stored K/V into ``buffers`` at ``start ..``, keys rotated from the
    positions ``stored_positions`` ``(3, n)`` they were computed at to ``positions`` ``(3, n)``.

    One rotation from where the keys were computed, however often the image moved since."""
    n = stored_positions.shape[1]
    delta = positions - stored_positions.to(positions.device)
    moved = bool((delta != 0).any())
    cos, sin = rotary(stored[0][0], delta) if moved else (None, None)
    for (keys, values), (keys_stored, values_stored) in zip(buffers, stored, strict=True):
        keys[:, :, start : start + n] = rotate(keys_stored, cos, sin) if moved else keys_stored
        values[:, :, start : start + n] = values_stored


def partial_prefill(
    decoder: Decoder, inputs_embeds: torch.Tensor, positions: torch.Tensor, recompute: torch.Tensor, buffers: KV
) -> None:
    """Run the recomputed positions through the decoder and write their K/V into ``buffers``.

    Args:
        decoder: the stock language model and its M-RoPE.
        inputs_embeds: ``(1, L, hidden)`` input embeddings of the prefill positions (text
            embeddings with the image features scattered in); only rows ``recompute`` are read.
        positions: ``(3, L)`` M-RoPE positions.
        recompute: ``(R,)`` sorted prompt indices to compute.
        buffers: per layer (keys, values) ``(1, kv_heads, L, head_dim)``, filled at every
            index not in ``recompute``.
    """
    if recompute.numel() == 0:
        return
    run_layers(decoder, inputs_embeds[:, recompute], positions[:, recompute], recompute, buffers)


class Rows(NamedTuple):
    """The prompt indices ``(R,)`` (sorted) that go through a layer, with their rotation and
    causal mask over the ``L`` buffer positions."""

    index: torch.Tensor
    cos: torch.Tensor
    sin: torch.Tensor
    mask: torch.Tensor

    @classmethod
    def at(
        cls, decoder: Decoder, like: torch.Tensor, positions: torch.Tensor, index: torch.Tensor, length: int
    ) -> Rows:
        """``index`` whose M-RoPE positions are ``positions`` ``(3, R)``, over ``length`` positions."""
        cos, sin = decoder.rotary(like, positions)
        return cls(index, cos, sin, causal_mask(index, length))

    def subset(self, keep: torch.Tensor) -> Rows:
        """The rows where ``keep`` ``(R,)`` is true."""
        return Rows(self.index[keep], self.cos[:, keep], self.sin[:, keep], self.mask[:, :, keep])


def run_layers(
    decoder: Decoder,
    hidden: torch.Tensor,
    positions: torch.Tensor,
    rows: torch.Tensor,
    buffers: KV,
    return_hidden: bool = False,
) -> torch.Tensor:
    """Positions ``rows`` ``(R,)`` (sorted) through every decoder layer over ``buffers``.

    ``hidden`` ``(1, R, hidden)`` are their input embeddings and ``positions`` ``(3, R)`` their
    M-RoPE positions; their K/V are written into ``buffers`` at ``rows``, and each attends to
    every buffer index up to its own. With ``return_hidden`` the final norm's output ``(1, R,
    hidden)`` is returned, as the model's last hidden state; without it (a prefill, whose
    outputs nothing reads) the last layer stops once its K/V are written, skipping its attention
    and MLP, and what is returned is that layer's input."""
    text_model = decoder.text_model
    through = Rows.at(decoder, hidden, positions, rows, buffers[0][0].shape[2])
    last = len(text_model.layers) - 1
    for index, layer in enumerate(text_model.layers):
        # Only the last layer's K/V are read later (by the last prompt token and the decode).
        hidden = layer_forward(layer, hidden, through, buffers[index], kv_only=index == last and not return_hidden)
    return text_model.norm(hidden) if return_hidden else hidden


def layer_forward(
    layer: torch.nn.Module, hidden: torch.Tensor, rows: Rows, kv: tuple[torch.Tensor, torch.Tensor], kv_only: bool
) -> torch.Tensor:
    """One decoder layer for ``rows``: their K/V written into the layer's buffers ``kv`` at
    ``rows.index``, then attention over the buffers and the MLP; the layer's output ``(1, R,
    hidden)``, or with ``kv_only`` its input once the K/V are written."""
    attn = layer.self_attn
    keys, values = kv
    normed = layer.input_layernorm(hidden)
    keys[:, :, rows.index], values[:, :, rows.index] = layer_kv(layer, normed, rows.cos, rows.sin)
    if kv_only:
        return hidden
    shape = (1, rows.index.numel(), -1, attn.head_dim)
    query_states = rotate(attn.q_proj(normed).view(shape).transpose(1, 2), rows.cos, rows.sin)
    # The layer's own scaling (Transformers 5 keeps it as attn.scaling; 4.51 uses 1/sqrt(d) inline).
    hidden = hidden + attn.o_proj(attend(query_states, keys, values, rows.mask, getattr(attn, "scaling", None)))
    return hidden + layer.mlp(layer.post_attention_layernorm(hidden))


def layer_kv(
    layer: torch.nn.Module, normed: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """A decoder layer's keys (after RoPE) and values ``(1, kv_heads, R, head_dim)`` of ``R``
    positions whose normed inputs are ``normed`` ``(1, R, hidden)``."""
    attn = layer.self_attn
    shape = (1, normed.shape[1], -1, attn.head_dim)
    keys = rotate(attn.k_proj(normed).view(shape).transpose(1, 2), cos, sin)
    return keys, attn.v_proj(normed).view(shape).transpose(1, 2)


# --- the blend (the cache setting blend_share): selection apart from the compute it steers -----


class Blend(NamedTuple):
    """The blend after the first layer: the rows that went through it (recomputed and
    approximate), their second layer's input, and each approximate position's second-layer
    K/V deviation from the reused K/V ``(A,)``."""

    rows: Rows
    hidden: torch.Tensor
    deviation: torch.Tensor


def blend_first_layer(
    decoder: Decoder,
    inputs_embeds: torch.Tensor,
    positions: torch.Tensor,
    recompute: torch.Tensor,
    approximate: torch.Tensor,
    buffers: KV,
) -> Blend:
    """The first step of CacheBlend's selective recompute (Yao et al. 2024) on ``partial_prefill``'s
    inputs: the recomputed positions and the ``approximate`` ones ``(A,)`` (sorted; reused, but
    not in the exact prefix, so computed in another prompt's context) run through the first layer
    together (the approximate ones' first-layer K/V need no context and are exact after the
    re-rotation; they are written fresh too); then the approximate positions' second-layer K/V,
    this prompt's, replace the reused ones, and how far they moved (squared distance over heads,
    keys and values) is each one's deviation. The model needs a second layer."""
    rows_index = torch.cat([recompute, approximate]).sort().values
    rows = Rows.at(decoder, inputs_embeds, positions[:, rows_index], rows_index, buffers[0][0].shape[2])
    layers = decoder.text_model.layers
    hidden = layer_forward(layers[0], inputs_embeds[:, rows_index], rows, buffers[0], kv_only=False)
    at = torch.searchsorted(rows_index, approximate)
    keys, values = buffers[1]
    fresh_keys, fresh_values = layer_kv(layers[1], layers[1].input_layernorm(hidden[:, at]), rows.cos[:, at],
                                        rows.sin[:, at])  # fmt: skip
    deviation = (fresh_keys - keys[:, :, approximate]).float().pow(2).sum(dim=(0, 1, 3))
    deviation += (fresh_values - values[:, :, approximate]).float().pow(2).sum(dim=(0, 1, 3))
    keys[:, :, approximate], values[:, :, approximate] = fresh_keys, fresh_values
    return Blend(rows, hidden, deviation)


def most_deviating(approximate: torch.Tensor, deviation: torch.Tensor, share: float) -> torch.Tensor:
    """The ``ceil(share * A)`` of the approximate positions ``(A,)`` of largest ``deviation``, sorted."""
    n_selected = math.ceil(share * approximate.numel())
    return approximate[deviation.topk(n_selected).indices].sort().values


def blend_rest(decoder: Decoder, blend: Blend, recompute: torch.Tensor, selected: torch.Tensor, buffers: KV) -> None:
    """The recomputed positions and the ``selected`` approximate ones through the layers after
    the first (the second layer's K/V written again, the same values); the other approximate
    positions keep their reused K/V from the third layer on."""
    keep = torch.isin(blend.rows.index, recompute) | torch.isin(blend.rows.index, selected)
    if not bool(keep.any()):
        return
    rows, hidden = blend.rows.subset(keep), blend.hidden[:, keep]
    layers = decoder.text_model.layers
    for index in range(1, len(layers)):
        hidden = layer_forward(layers[index], hidden, rows, buffers[index], kv_only=index == len(layers) - 1)


def first_layer_kv(text_model: torch.nn.Module, inputs: torch.Tensor) -> torch.Tensor:
    """``(n, k_dim + v_dim)``: the first decoder layer's keys (before RoPE) and values of ``n``
    positions whose inputs are ``inputs`` ``(n, hidden)``. At layer 0 they depend on a
    position's input alone (RoPE only rotates the keys by position), so no attention is needed."""
    layer = text_model.layers[0]
    normed = layer.input_layernorm(inputs)
    return torch.cat([layer.self_attn.k_proj(normed), layer.self_attn.v_proj(normed)], dim=-1)
