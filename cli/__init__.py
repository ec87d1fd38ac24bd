"""The ``freqcache`` command-line interface."""
