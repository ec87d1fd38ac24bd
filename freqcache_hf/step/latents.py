"""InternVLA-N1's latent pass from the session's cache.

After ``generate`` the session holds the K/V of the prompt and of the answer but its last token,
exactly as the decode computed them, so the latent pass (``generate_latents(output_ids,
pixel_values, image_grid_thw)``: a full forward over the prompt, the answer and ``n_query``
latent queries) needs only the answer's last token, the model's trajectory-start tokens if it
appends any, and the latent queries, with no vision encoder.
"""

from __future__ import annotations

import torch

from freqcache_hf.kv import engine
from freqcache_hf.pixels import image_keys
from freqcache_hf.session import Session


def continues_last_step(
    session: Session, input_ids: torch.Tensor, pixel_values: torch.Tensor | None, image_grid_thw: torch.Tensor | None
) -> bool:
    """Whether a latent pass's inputs are the session's last output and that prompt's images."""
    last = session.sequence
    if last is None or input_ids.dim() != 2 or input_ids.shape != (1, last.shape[0]):
        return False
    if not torch.equal(input_ids[0].to(last.device), last) or pixel_values is None or image_grid_thw is None:
        return False
    return image_keys(pixel_values, image_grid_thw) == [span.key for span in session.cached.images]


def latent_pass(adapter: object, session: Session, latent_queries: torch.Tensor, start_ids: list[int]) -> torch.Tensor:
    """The last hidden states ``(1, n_query, hidden)`` of ``latent_queries`` ``(1, n_query,
    hidden)`` appended, after ``start_ids``, to the session's last output, over its cached K/V."""
    n_cached = session.cached.length
    start = torch.tensor(start_ids, dtype=session.sequence.dtype, device=session.sequence.device)
    ids = torch.cat([session.sequence[n_cached:], start])
    embeds = torch.cat([adapter.text_model.embed_tokens(ids)[None], latent_queries.to(session.kv[0][0].dtype)], dim=1)
    n_new = embeds.shape[1]
    # Latent queries are text positions: M-RoPE continues one by one after the answer.
    positions = session.cached.extend(torch.zeros(n_new, dtype=ids.dtype, device=ids.device)).position_ids
    buffers = engine.extended_buffers(session.kv, n_new)
    rows = torch.arange(n_cached, n_cached + n_new, device=embeds.device)
    hidden = engine.run_layers(adapter.decoder, embeds, positions[:, n_cached:], rows, buffers, return_hidden=True)
    return hidden[:, -latent_queries.shape[1] :]
