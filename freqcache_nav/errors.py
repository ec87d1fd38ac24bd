"""The harness's own error: bad input to the navigation task, its policy or its trainer (a
``ValueError`` with a one-line reason; the command line prints it as ``error: …``)."""


class NavError(ValueError):
    """Bad input to the navigation harness: an episode, a setting of System 1 or of a training run,
    demonstrations collected otherwise, a checkpoint that is no policy, a world that cannot render."""
