"""A small closed-loop navigation task for measuring what FreqCache does to a robot's outcome.

``task`` (seeded episodes, actions, geometry) and ``geodesic`` (shortest paths) are pure numpy;
``expert`` is the scripted teacher; ``rollout`` runs episodes and scores them (SR, SPL, NE, OS);
``world`` renders them in MiniWorld (the ``sim`` extra); ``policy`` turns a Qwen2.5-VL model into
an action chooser; ``training`` builds the behaviour-cloning data and trains the shipped policy.
"""
