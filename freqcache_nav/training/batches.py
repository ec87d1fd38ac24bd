"""The batches: prompts built as ``policy.System2.inputs`` builds them at evaluation, the answers'
targets, the image patches cut in torch (``patchify``: the image processor on every sample costs
more than the model) and the labels the heads read."""

from __future__ import annotations

import random
from typing import Any

import numpy as np
import torch

from freqcache_hf.prompts import sample_history
from freqcache_nav.policy import goal_instruction, system2_messages
from freqcache_nav.sighting import answer_text, sighting_from_map
from freqcache_nav.task import COLOURS, KINDS, colour_and_kind
from freqcache_nav.training.demonstrations import Demonstrations, kind_maps


def patchify(frames: torch.Tensor, mean: tuple[float, ...], std: tuple[float, ...], patch: int = 14,
             merge: int = 2, temporal: int = 2) -> torch.Tensor:  # fmt: skip
    """The Qwen2-VL image processor's ``pixel_values`` for ``(N, H, W, 3)`` uint8 frames whose
    sides are multiples of ``patch * merge`` (no resize): rescale, normalise, repeat in time and
    cut into (t, h/m, w/m, m, m) ordered patches of (channel, temporal, p, p)."""
    n, height, width, _ = frames.shape
    x = frames.permute(0, 3, 1, 2).float() / 255.0
    x = (x - torch.tensor(mean).view(1, 3, 1, 1)) / torch.tensor(std).view(1, 3, 1, 1)
    x = x[:, None].expand(n, temporal, 3, height, width)
    gh, gw = height // patch, width // patch
    x = x.reshape(n, temporal, 3, gh // merge, merge, patch, gw // merge, merge, patch)
    x = x.permute(0, 3, 6, 4, 7, 2, 1, 5, 8)
    return x.reshape(n * gh * gw, 3 * temporal * patch * patch)


class Batches:
    """Training batches: prompt plus answer ids (right-padded), attention mask, pixel values,
    grids, the answer's targets (``-100`` where no answer token is predicted), the positions of
    each prompt's current-view tokens and their goal map."""

    def __init__(self, demos: Demonstrations, processor: Any, prompt: str = "goal") -> None:
        self.demos, self.processor, self.tokenizer, self.prompt = demos, processor, processor.tokenizer, prompt
        self.mean = tuple(processor.image_processor.image_mean)
        self.std = tuple(processor.image_processor.image_std)
        self.pad = self.tokenizer.pad_token_id
        self.end = self.tokenizer.convert_tokens_to_ids("<|im_end|>")
        height, width = demos.frames[0].shape[1:3]
        image_processor = processor.image_processor
        token = image_processor.patch_size * image_processor.merge_size  # 28 for Qwen2.5-VL
        self.rows, self.cols = height // token, width // token
        self.grid = [1, height // image_processor.patch_size, width // image_processor.patch_size]
        self.image_token_id = self.tokenizer.convert_tokens_to_ids(processor.image_token)  # 4.51's lacks the id
        # Transformers 5 computes M-RoPE's 2-D image positions only when told which tokens are
        # image tokens; without mm_token_type_ids a forward silently falls back to 1-D positions.
        self.token_types = "mm_token_type_ids" in processor.model_input_names
        self._prompts: dict[tuple[str, int, int], tuple[list[int], int]] = {}
        self.kind_maps = kind_maps(demos)

    def prompt_ids(self, name: str, n_history: int = 0, phrase_seed: int = 0) -> list[int]:
        """Token ids of the prompt asking for ``name`` over ``n_history`` history views and the
        current one, the phrase before it drawn from ``phrase_seed`` (cached: they depend on
        nothing else)."""
        return self._prompt(name, n_history, phrase_seed)[0]

    def instruction_end(self, name: str, n_history: int = 0, phrase_seed: int = 0) -> int:
        """Index in ``prompt_ids`` of the first token after the instruction's goal name."""
        return self._prompt(name, n_history, phrase_seed)[1]

    def _prompt(self, name: str, n_history: int, phrase_seed: int) -> tuple[list[int], int]:
        key = (name, n_history, phrase_seed)
        if key not in self._prompts:
            messages = system2_messages(name, self.prompt, n_history, random.Random(phrase_seed))
            text = self.processor.apply_chat_template(messages, add_generation_prompt=True)
            pad = self.processor.image_token * (self.rows * self.cols)
            encoded = self.tokenizer(text.replace(self.processor.image_token, pad), return_offsets_mapping=True)
            # The instruction precedes every image, so its offsets are the same in ``text``.
            instruction = goal_instruction(name)
            name_end = text.index(instruction) + len(instruction)
            end = next(i for i, (start, _) in enumerate(encoded["offset_mapping"]) if start >= name_end)
            self._prompts[key] = (encoded["input_ids"], end)
        return self._prompts[key]

    def answer_ids(self, goal_map: np.ndarray) -> list[int]:
        """The answer's tokens for ``goal_map``, then the end of the turn."""
        return [*self.tokenizer.encode(answer_text(sighting_from_map(goal_map)), add_special_tokens=False), self.end]

    def make(self, chosen: list[int], mirrored: list[bool], histories: list[tuple[int, int]] | None = None) -> dict:
        """A batch of the samples ``demos.samples[i]`` for ``i`` in ``chosen``; a ``mirrored``
        sample's views and goal map are flipped left-right (its answer follows from the map);
        ``histories``: per sample, how many history views it is shown and the seed of the phrase
        before its view (none and 0 when not given)."""
        views, rows, maps, kind_rows, goals = [], [], [], [], []
        for index, flip, (n_history, phrase) in zip(chosen, mirrored, histories or [(0, 0)] * len(chosen), strict=True):
            episode, view_index, name = self.demos.samples[index]
            shown = [*sample_history(view_index, n_history), view_index]
            images, goal_map = self.demos.frames[episode][shown], self.demos.goal_maps[index]
            kinds = self.kind_maps[(episode, view_index)]
            if flip:
                images = np.ascontiguousarray(images[:, :, ::-1])
                goal_map, kinds = (np.ascontiguousarray(a[:, ::-1]) for a in (goal_map, kinds))
            prompt, answer = self.prompt_ids(name, len(shown) - 1, phrase), self.answer_ids(goal_map)
            views.extend(images)
            rows.append((prompt, answer))
            maps.append(goal_map.reshape(-1))
            kind_rows.append(kinds.reshape(-1, len(KINDS)))
            colour, kind = colour_and_kind(name)
            goals.append((self.instruction_end(name, len(shown) - 1, phrase), COLOURS.index(colour), KINDS.index(kind)))
        length = max(len(p) + len(a) for p, a in rows)
        input_ids = torch.full((len(rows), length), self.pad)
        attention = torch.zeros((len(rows), length), dtype=torch.long)
        targets = torch.full((len(rows), length), -100)
        for i, (prompt, answer) in enumerate(rows):
            ids = prompt + answer
            input_ids[i, : len(ids)] = torch.tensor(ids)
            attention[i, : len(ids)] = 1
            targets[i, len(prompt) - 1 : len(ids) - 1] = torch.tensor(answer)  # position t predicts token t + 1
        image = input_ids == self.image_token_id
        n_cells = self.rows * self.cols
        batch = {
            "input_ids": input_ids,
            "attention_mask": attention,
            "pixel_values": patchify(torch.from_numpy(np.stack(views)), self.mean, self.std),
            "image_grid_thw": torch.tensor([self.grid] * len(views)),
            "targets": targets,
            # The current view's tokens: the last image of each prompt.
            "cell_positions": torch.stack([torch.nonzero(row)[-n_cells:, 0] for row in image]),
            "goal_maps": torch.from_numpy(np.stack(maps)).float(),
            "kind_maps": torch.from_numpy(np.stack(kind_rows)).float(),
            # Per prompt: the first position after the instruction, the goal's colour and kind.
            "goals": torch.tensor(goals),
        }
        if self.token_types:
            batch["mm_token_type_ids"] = image.long()
        return batch

    def model_inputs(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """What the model's forward takes, as the processor would have given it."""
        names = ["input_ids", "attention_mask", "pixel_values", "image_grid_thw"]
        return {name: batch[name] for name in names + (["mm_token_type_ids"] if self.token_types else [])}
