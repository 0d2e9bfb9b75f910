"""Industrial edge controller: multi-loop PI plus an online-learning neural controller."""

__version__ = "0.1.0"
