"""A small closed-loop navigation task for measuring what FreqCache does to a robot's outcome.

``task`` (seeded episodes at three levels of distractors, actions, geometry) and ``geodesic``
(shortest paths) are pure numpy; ``expert`` is the scripted teacher that drives the training
data; ``rollout`` runs episodes and scores them (SR, SPL, NE, OS); ``world`` renders them in
MiniWorld (the ``sim`` extra). The policy is InternVLA-N1's split: ``sighting`` is what System 2
answers (the goal's cell on the token grid), ``policy`` asks a Qwen2.5-VL checkpoint for it,
``pilot`` is the scripted System 1 that drives from it, and ``training`` collects the data and
trains System 2 from random weights.
"""
