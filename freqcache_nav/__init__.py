"""The navigation harness beside the library: a small closed-loop task for measuring what
FreqCache does to a robot's outcome (``freqcache eval``), kept apart from ``freqcache_hf`` as
kvpress keeps its evaluation apart. It uses only the library's public API (``freqcache_hf.prompts``,
``freqcache_hf.checkpoints``, ``freqcache_hf.errors``, and models patched through
``from_pretrained``); no library module imports it, only the command line on top of both.

``task`` (seeded episodes at three levels of distractors, actions, geometry) and ``geodesic``
(shortest paths) are numpy; ``expert`` is the scripted teacher that drives the training data;
``rollout`` runs episodes and scores them (SR, SPL, NE, OS); ``world`` renders them in MiniWorld
(the ``sim`` extra). The policy is InternVLA-N1's split: ``sighting`` is what System 2 answers
(the goal's cell on the token grid), ``policy`` asks a Qwen2.5-VL checkpoint for it, ``pilot``
is the scripted System 1 that drives from it, ``training`` collects the data and trains System 2,
``checkpoint`` builds its checkpoints, ``stats`` gives the paired statistics of ΔSR, and
``bundled`` finds the shipped policy (``data/policy``).
"""
