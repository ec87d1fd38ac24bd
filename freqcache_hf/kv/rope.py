"""Moving cached keys to new positions: RoPE is a rotation, so RoPE(x, p + d) = R(d) RoPE(x, p).

Keys are cached after RoPE. Qwen2.5-VL's M-RoPE rotates sections of the head dimension by the
temporal, height and width position; a token that moved by (dt, dh, dw) needs the rotation by
exactly that, section by section, which is what the model's own rotary embedding produces when
given the position delta instead of a position (its angles are linear in the position).
"""

from __future__ import annotations

import torch


def rotate_half(x: torch.Tensor) -> torch.Tensor:
    """The second half of the last dimension, negated, then the first half (RoPE's pairing)."""
    first, second = x.chunk(2, dim=-1)
    return torch.cat((-second, first), dim=-1)


def rotate(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Apply a rotation ``(1, N, head_dim)`` cos/sin to queries or keys ``(1, heads, N, head_dim)``:
    ``x * cos + rotate_half(x) * sin``, RoPE's formula."""
    cos, sin = cos.unsqueeze(1), sin.unsqueeze(1)
    return x * cos + rotate_half(x) * sin


def check_rotary_is_a_rotation(rotary_emb: torch.nn.Module) -> None:
    """Re-rotation needs cos/sin that are a pure rotation (no attention scaling, angles linear in
    the position). Raise for RoPE variants where that does not hold."""
    scaling = getattr(rotary_emb, "attention_scaling", 1.0)
    rope_type = getattr(rotary_emb, "rope_type", "default")
    if rope_type not in ("default", "mrope") or abs(float(scaling) - 1.0) > 1e-12:
        raise ValueError(
            f"FreqCache needs plain M-RoPE to move cached keys; this model uses rope_type={rope_type!r} "
            f"with attention scaling {scaling}"
        )
