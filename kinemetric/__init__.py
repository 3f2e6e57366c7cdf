"""Kinemetric: motion-capture retrieval under a learned semi-supervised distance."""

__version__ = "0.1.0"
