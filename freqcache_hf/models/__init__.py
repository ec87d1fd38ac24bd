"""Model integrations: the ``from_pretrained(cache_strategy=...)`` patch and the Qwen2.5-VL engine."""
