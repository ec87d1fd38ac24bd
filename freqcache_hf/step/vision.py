"""The vision stage: the vision tower's features of the images a plan needs them for.

The vision tower sees each image alone, so a frame's features do not depend on the rest of the
prompt: they are kept per session (up to ``max_vision_frames``, least recently used dropped) and
computed once. An image needs them where a token of it is recomputed, where the blend runs its
reused tokens through the first layer, and, for the current view, where a model-aware check reads
them.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from freqcache_hf.selection.checks import CheckSettings
from freqcache_hf.session import Session
from freqcache_hf.step.plan import ReusePlan


@dataclass(frozen=True)
class Features:
    """Vision features by image index (the images that need them), and which images went through
    the vision tower at this step (the others' came from the session, or were not needed)."""

    by_image: dict[int, torch.Tensor]
    computed: list[bool]

    def current(self, plan: ReusePlan) -> torch.Tensor:
        """The current view's features ``(h * w, hidden)``."""
        return self.by_image[len(plan.layout.images) - 1]


def needed_images(plan: ReusePlan, checks: CheckSettings | None) -> list[int]:
    """The images whose features ``plan`` needs (by index)."""
    layout = plan.layout
    needed = torch.zeros(layout.length, dtype=torch.bool, device=plan.recompute.device)
    needed[plan.recompute] = True
    if plan.approximate is not None:  # the blend runs them through the first layer
        needed[plan.approximate] = True
    if checks is not None and checks.needs_features:  # the checks read the current view's
        needed[layout.images[-1].start : layout.images[-1].end] = True
    return [k for k, span in enumerate(layout.images) if bool(needed[span.start : span.end].any())]


def vision_features(adapter: object, session: Session, plan: ReusePlan, checks: CheckSettings | None) -> Features:
    """The features ``plan`` needs: from the session's cache where it holds them, else through the
    vision tower (all missing images in one call); every needed image's kept for later steps."""
    layout, slices = plan.layout, plan.prompt.slices
    wanted = needed_images(plan, checks)
    missing = [k for k in wanted if layout.images[k].key not in session.vision]
    computed: dict[int, torch.Tensor] = {}
    if missing:
        pixels = torch.cat([slices[k][0] for k in missing])
        grids = torch.stack([slices[k][1] for k in missing])
        computed = dict(zip(missing, adapter.image_features(pixels, grids), strict=True))
    # A value just computed is used even if the budget is smaller than the prompt.
    by_image = {k: computed[k] if k in missing else session.vision.get(layout.images[k].key) for k in wanted}
    for k in wanted:
        session.vision.put(layout.images[k].key, by_image[k])
    return Features(by_image, [k in missing for k in range(len(layout.images))])
