"""torchhsmm: sensorimotor hidden semi-Markov models for adaptive assistance (Pignat & Calinon 2017)."""

__version__ = "0.1.0"
