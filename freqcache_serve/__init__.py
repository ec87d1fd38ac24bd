"""``freqcache serve``: one System-2 server for a fleet of robots and evaluation workers.

The model is loaded once; every request is a step of one session (one robot), and each
session's FreqCache history is kept apart from the others', bounded by one memory budget across
them all. Two routes step a session: OpenAI's ``POST /v1/chat/completions`` (the client sends the
whole prompt) and InternNav's real-world ``POST /eval_dual`` (the client sends a camera frame;
the server keeps the robot's frames and builds InternNav's System-2 prompt).

Layers, imports pointing one way: ``settings`` (one validated value), ``images`` and ``requests``
(what a request may hold, checked before anything runs), ``sessions`` (the table, the budget),
``worker`` (the model's one thread: the steps), ``metrics``, and ``app`` (the routes) on top. It
imports the library's public API only, never the command line or the navigation harness.
"""
