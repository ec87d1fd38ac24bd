"""An InternVLA-N1-shaped model for tests and benchmarks, written from the structure of InternNav's
public source (``internnav/model/basemodel/internvla_n1/``): a Qwen2.5-VL subclass whose
``get_model()`` holds ``latent_queries`` ``(1, n_query, hidden)``, ``get_n_query()`` reads
``config.n_query``, and ``generate_latents(output_ids, pixel_values, image_grid_thw)`` runs the
vision encoder over every image and a full forward over the ids followed by ``n_query`` latent
tokens, returning their last hidden states. Only the latent pass is modelled (no System 1).

InternNav's releases of August and September 2025 appended a trajectory-start token
(``TRAJ_START_TOKEN_INDEX``) after the answer, before the latent queries; later ones do not.
:class:`InternVLAN1ShapedStartToken` is that older variant."""

from __future__ import annotations

from pathlib import Path

import torch
from transformers import Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration

from freqcache_hf.checkpoints import save_tiny_model
from freqcache_hf.models.backends import backend

# InternNav's is 151665 in Qwen's vocabulary; any text id of the tiny tokenizer stands in for it.
TRAJ_START_TOKEN_INDEX = 7


class InternVLAN1Shaped(Qwen2_5_VLForConditionalGeneration):
    """InternVLA-N1's System 2 with its latent pass (random weights)."""

    def __init__(self, config: Qwen2_5_VLConfig) -> None:
        super().__init__(config)
        hidden = backend().text_model(self).config.hidden_size
        self.get_model().latent_queries = torch.nn.Parameter(torch.randn(1, config.n_query, hidden) * 0.02)

    def get_model(self) -> torch.nn.Module:
        return self.model

    def get_n_query(self) -> int:
        return self.get_model().config.n_query

    @torch.no_grad()
    def generate_latents(
        self, input_ids: torch.Tensor, pixel_values: torch.Tensor, image_grid_thw: torch.Tensor
    ) -> torch.Tensor:
        return self.latent_pass(input_ids, pixel_values, image_grid_thw)

    def latent_pass(
        self, input_ids: torch.Tensor, pixel_values: torch.Tensor, image_grid_thw: torch.Tensor
    ) -> torch.Tensor:
        """InternNav's algorithm: image features scattered into the text embeddings, the latent
        queries appended as trajectory tokens, M-RoPE of the whole sequence, one full forward."""
        text_model = backend().text_model(self)
        n_query = self.get_n_query()
        text_embeds = text_model.embed_tokens(input_ids)
        image_idx = input_ids == self.config.image_token_id
        image_embeds = torch.cat(backend().image_features(self, pixel_values, image_grid_thw))
        text_embeds[image_idx] = image_embeds.to(text_embeds.dtype)[: int(image_idx.sum())]
        latent_queries = self.get_model().latent_queries.repeat(text_embeds.shape[0], 1, 1)
        text_embeds = torch.cat([text_embeds, latent_queries.to(text_embeds.dtype)], dim=1)
        # The trajectory tokens are text to M-RoPE; any text id (here the last one) stands in for InternNav's.
        traj = input_ids[:, -1:].repeat(1, n_query)
        position_ids, _ = backend().rope_index(self, torch.cat([input_ids, traj], dim=1), image_grid_thw, None, None)
        outputs = text_model(
            inputs_embeds=text_embeds, position_ids=position_ids, output_hidden_states=True, return_dict=True
        )
        return outputs.hidden_states[-1][:, -n_query:, :]


class InternVLAN1ShapedStartToken(InternVLAN1Shaped):
    """InternNav's releases of August and September 2025: a trajectory-start token after the answer."""

    @torch.no_grad()
    def generate_latents(
        self, input_ids: torch.Tensor, pixel_values: torch.Tensor, image_grid_thw: torch.Tensor
    ) -> torch.Tensor:
        start = torch.full((1, 1), TRAJ_START_TOKEN_INDEX, dtype=input_ids.dtype, device=input_ids.device)
        return self.latent_pass(torch.cat([input_ids, start], dim=1), pixel_values, image_grid_thw)


def save_tiny_internvla(path: str | Path, size: str = "tiny", n_query: int = 4, seed: int = 0) -> Path:
    """A checkpoint folder of :class:`InternVLAN1Shaped`: the random Qwen2.5-VL checkpoint of
    ``size`` (:func:`save_tiny_model`) with seeded latent queries, loadable by that class under
    the Transformers line that wrote it (and by :class:`InternVLAN1ShapedStartToken`)."""
    out = save_tiny_model(path, size=size, seed=seed)
    config = Qwen2_5_VLConfig.from_pretrained(out)
    config.n_query = n_query
    stock = Qwen2_5_VLForConditionalGeneration.from_pretrained(out)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = InternVLAN1Shaped(config).to(torch.float32)
    missing, unexpected = model.load_state_dict(stock.state_dict(), strict=False)
    if unexpected or missing != ["model.latent_queries"]:
        raise RuntimeError(f"InternVLA-N1 checkpoint: missing {missing}, unexpected {unexpected}")
    model.save_pretrained(out)
    return out
