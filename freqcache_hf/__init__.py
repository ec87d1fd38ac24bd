"""freqcache-hf: training-free FreqCache token reuse for Qwen2.5-VL navigation models."""

__version__ = "0.1.0"
