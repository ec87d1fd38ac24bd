"""Moving cached keys to new positions: RoPE is a rotation, so RoPE(x, p + d) = R(d) RoPE(x, p).

Keys are cached after RoPE. Qwen2.5-VL's M-RoPE rotates sections of the head dimension by the
temporal, height and width position; a token that moved by (dt, dh, dw) needs the rotation by
exactly that, section by section, which is what the model's own rotary embedding produces when
given the position delta instead of a position (its angles are linear in the position).
"""

from __future__ import annotations

import torch
from transformers.models.qwen2_5_vl.modeling_qwen2_5_vl import rotate_half


def rotation_for(
    rotary_emb: torch.nn.Module, delta: torch.Tensor, like: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """cos, sin ``(1, N, head_dim)`` of the rotation by ``delta`` ``(3, N)`` (t, h, w position
    changes), in the dtype of ``like``."""
    return rotary_emb(like, delta.view(3, 1, -1))


def rotate(keys: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Apply a rotation to keys ``(1, heads, N, head_dim)``: the second half of RoPE's formula."""
    cos, sin = cos.unsqueeze(1), sin.unsqueeze(1)
    return keys * cos + rotate_half(keys) * sin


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
