"""Hyperparameters of the frequency analysis, with the paper's and the measured default presets.

Every number of the analysis that changes a reuse decision lives here. ``FrequencyConfig.paper()``
applies the paper's formulas and values literally; ``FrequencyConfig.default()`` holds the choices
measured on the HoloLens office walk, with the budget and the pixel gate chosen by outcome on the
navigation task's val episodes (see ``docs/default-preset.md``). The model-aware checks, which
read the model rather than the pixels, are :class:`freqcache_hf.selection.checks.CheckSettings`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Literal

from freqcache_hf.frequency.spectra import WindowKind
from freqcache_hf.validate import check_fields

EntropyNorm = Literal["raw", "log_n", "calibrated"]
PresetName = Literal["default", "paper"]


@dataclass(frozen=True)
class FrequencyConfig:
    """All hyperparameters of Modules I–III and the fusion (paper Sections 3–4, Alg. 1).

    Attributes:
        block_size: pixels per visual token side (P); 28 for Qwen2.5-VL (patch 14 × merge 2).
        spectrum_scale: average-pool factor applied before the global FFTs (Sim_freq, phase
            correlation, entropy) and the token gate; shifts are reported in full-resolution
            pixels. Module II's block DCT always runs at full resolution.
        window: ``none``, ``hann`` or ``tukey``: subtract the frame mean and apply this 2-D window
            before every global FFT. Without one the image border dominates the spectrum.
        window_taper: share of each axis the ``tukey`` window tapers (half on each side).
        include_dc: keep the DC term in the amplitude cosine of Eq. 3-3 and in the entropy of
            Eq. 3-6 (with ``window`` the mean is removed first, so DC is near zero anyway).
        tau_mig: flush when Sim_freq < tau_mig (Module I).
        min_confidence: flush when the phase-correlation peak is below this: no reliable shift,
            the frames are unrelated or moved too far to align.
        pc_lowpass_sigma: Gaussian weight (cycles per analysed pixel) on the phase-correlation cross-power
            spectrum; ``None`` for the paper's plain Eq. 4-1.
        subpixel: refine the correlation peak with a parabola along each axis.
        token_gate: per-token check of the aligned source block (not in the paper): a token is a
            candidate only if its block differs from its source block by at most
            ``token_change_max`` (mean absolute luminance difference, after matching the frame
            means). It also absorbs the residual of a shift that is not a whole block.
        token_change_max: threshold of the per-token gate, luminance units in [0, 1].
        cut_change_max: the scene-cut test's own per-token threshold: ``min_match_share`` is a
            share of the aligned tokens that changed by at most this. Apart from
            ``token_change_max`` so that a looser gate for candidates leaves the cut as strict.
        min_match_share: flush when fewer than this share of the aligned tokens change by at
            most ``cut_change_max`` (a scene cut seen per token; only with ``token_gate``).
        dct_cutoff: the low-frequency quadrant that H(u, v) zeroes (Eq. 3-4); ``None`` means the
            paper's max(1, floor(P / 4)).
        edge_lambda: lambda of the refresh mask E > mu_E + lambda * sigma_E (Eq. 4-3).
        entropy_norm: how the spectral entropy Psi (Eq. 3-6) enters Eq. 4-4. ``raw``: literally,
            in nats. ``log_n``: divided by log of the number of frequencies, in [0, 1].
            ``calibrated``: the ``log_n`` value mapped through (psi - entropy_ref) /
            entropy_temperature and clamped at 0, so that alpha spans its bounds on real scenes.
        entropy_ref: normalised entropy that maps to alpha_max (``calibrated`` only).
        entropy_temperature: normalised-entropy scale of the exponential (``calibrated`` only).
        alpha_min, alpha_max: bounds of the reuse budget alpha_t (Eq. 4-4).
        migration: Module I's alignment; ``False`` (an ablation) keeps every token at its own
            position, shift (0, 0), whatever phase correlation finds.
        edge_refresh: Module II's refresh mask; ``False`` (an ablation) marks no token as an edge.
        fixed_alpha: replace Module III by a fixed budget alpha_t (an ablation); ``None`` for the
            entropy-driven budget.
        max_reuse_age: how many consecutive steps a token of the current frame may be reused
            before it is recomputed (not in the paper: a reused token's K/V came from an older
            frame's context, and each reuse carries that approximation one step further);
            ``None`` for no bound. Applied by the KV engine's caller, which knows each token's age.
        preset_name: the preset the other fields started from (``default`` or ``paper``); not
            a setting of its own: a strategy refuses a config of another preset than its own.

    Every field is type-checked (an int is accepted for a float); ``from_settings`` also refuses
    names that are not fields.
    """

    block_size: int = 28
    spectrum_scale: int = 2
    window: WindowKind = "tukey"
    window_taper: float = 0.5
    include_dc: bool = False
    tau_mig: float = 0.6
    min_confidence: float = 0.12
    pc_lowpass_sigma: float | None = 0.05
    subpixel: bool = True
    token_gate: bool = True
    token_change_max: float = 0.3
    cut_change_max: float = 0.08
    min_match_share: float = 0.1
    dct_cutoff: int | None = None
    edge_lambda: float = 0.25
    entropy_norm: EntropyNorm = "calibrated"
    entropy_ref: float = 0.40
    entropy_temperature: float = 0.06
    alpha_min: float = 0.5
    alpha_max: float = 0.9
    migration: bool = True
    edge_refresh: bool = True
    fixed_alpha: float | None = None
    max_reuse_age: int | None = None
    preset_name: PresetName = "default"

    def __post_init__(self) -> None:
        check_fields(self, "FreqCache setting")
        if self.block_size < 2:
            raise ValueError(f"block_size must be at least 2, got {self.block_size}")
        if not 0.0 <= self.alpha_min <= self.alpha_max <= 1.0:
            raise ValueError(f"need 0 <= alpha_min <= alpha_max <= 1, got alpha_min {self.alpha_min}, "
                             f"alpha_max {self.alpha_max} (the default's alpha_min is 0.5: give both to lower "
                             "the budget)")  # fmt: skip
        if self.entropy_norm not in ("raw", "log_n", "calibrated"):
            raise ValueError(f"entropy_norm must be raw, log_n or calibrated, got {self.entropy_norm!r}")
        if self.spectrum_scale < 1 or self.block_size % self.spectrum_scale:
            raise ValueError(f"spectrum_scale must be a divisor of block_size, got {self.spectrum_scale}")
        if self.window not in ("none", "hann", "tukey"):
            raise ValueError(f"window must be none, hann or tukey, got {self.window!r}")
        shares = ("tau_mig", "min_confidence", "min_match_share", "token_change_max", "cut_change_max")
        for name in (*shares, "window_taper", "entropy_ref"):
            if not 0.0 <= getattr(self, name) <= 1.0:  # each compares a value that lies in [0, 1]
                raise ValueError(f"{name} must lie in [0, 1], got {getattr(self, name)}")
        if self.pc_lowpass_sigma is not None and self.pc_lowpass_sigma <= 0:
            raise ValueError(
                f"pc_lowpass_sigma must be positive (or None for no weighting), got {self.pc_lowpass_sigma}"
            )
        if self.entropy_temperature <= 0:
            raise ValueError(f"entropy_temperature must be positive, got {self.entropy_temperature}")
        if self.fixed_alpha is not None and not 0.0 <= self.fixed_alpha <= 1.0:
            raise ValueError(f"fixed_alpha must lie in [0, 1], got {self.fixed_alpha}")
        if self.max_reuse_age is not None and self.max_reuse_age < 1:
            raise ValueError(f"max_reuse_age must be at least 1 (or None for no bound), got {self.max_reuse_age}")
        if self.dct_cutoff is not None and not 1 <= self.dct_cutoff <= self.block_size:
            raise ValueError(f"dct_cutoff must lie in [1, block_size], got {self.dct_cutoff}")

    @classmethod
    def paper(cls, **overrides: object) -> FrequencyConfig:
        """The paper's literal method: raw spectra with DC, Eq. 4-4 on raw entropy, no gate."""
        values: dict[str, object] = dict(
            spectrum_scale=1,
            window="none",
            include_dc=True,
            tau_mig=0.12,
            min_confidence=0.0,
            pc_lowpass_sigma=None,
            subpixel=False,
            token_gate=False,
            min_match_share=0.0,
            edge_lambda=0.25,
            entropy_norm="raw",
            alpha_min=0.08,
            alpha_max=0.5,
            preset_name="paper",
        )
        values.update(overrides)
        return cls(**values)  # type: ignore[arg-type]

    @classmethod
    def default(cls, **overrides: object) -> FrequencyConfig:
        """The measured default (the field defaults of this class)."""
        return cls(**overrides)  # type: ignore[arg-type]

    @classmethod
    def preset(cls, name: str, **overrides: object) -> FrequencyConfig:
        """Look a preset up by name (``default`` or ``paper``)."""
        presets = {"default": cls.default, "paper": cls.paper}
        if name not in presets:
            raise ValueError(f"unknown preset {name!r}; choose one of: {', '.join(presets)}")
        return presets[name](**overrides)

    @classmethod
    def from_settings(cls, preset: str, settings: Mapping[str, object]) -> FrequencyConfig:
        """Preset ``preset`` with ``settings`` (field name -> value) applied, every name and value
        checked: the one way strategies, ``from_pretrained`` and the CLI build a config."""
        known = setting_names()
        for name in settings:
            if name not in known:
                raise ValueError(f"unknown FreqCache setting {name!r}; known: {', '.join(known)}")
        return cls.preset(preset, **settings)

    def replace(self, **changes: object) -> FrequencyConfig:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)  # type: ignore[arg-type]

    def unread(self) -> dict[str, str]:
        """The settings this config's other settings leave unused, each with the reason: a value
        given for one of them would change nothing, so strategies refuse it."""
        switches = [
            (self.fixed_alpha is not None, "fixed_alpha is set",
             ("alpha_min", "alpha_max", "entropy_norm", "entropy_ref", "entropy_temperature")),
            (self.fixed_alpha is None and self.entropy_norm != "calibrated",
             f"entropy_norm is {self.entropy_norm!r}", ("entropy_ref", "entropy_temperature")),
            (not self.edge_refresh, "edge_refresh is off", ("edge_lambda",)),
            (not self.token_gate, "token_gate is off", ("token_change_max", "cut_change_max", "min_match_share")),
            (self.window != "tukey", f"window is {self.window!r}", ("window_taper",)),
            (not self.migration, "migration is off", ("subpixel",)),
        ]  # fmt: skip
        return {name: reason for on, reason, names in switches if on for name in names}

    @property
    def effective_dct_cutoff(self) -> int:
        """The cutoff of Eq. 3-4: max(1, floor(P / 4)) unless set explicitly."""
        return self.dct_cutoff if self.dct_cutoff is not None else max(1, self.block_size // 4)


def setting_names() -> list[str]:
    """The fields a user may set (every field but ``preset_name``)."""
    return [field.name for field in dataclasses.fields(FrequencyConfig) if field.name != "preset_name"]
