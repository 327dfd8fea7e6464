"""torchhsmm: sensorimotor hidden semi-Markov models for adaptive assistance (Pignat & Calinon 2017)."""

__version__ = "0.1.0"

from .em import Anneal, EMConfig  # noqa: E402
from .hsmm import HSMM  # noqa: E402
from .online import Filter  # noqa: E402
from .skill import Skill  # noqa: E402

__all__ = ["HSMM", "EMConfig", "Filter", "Skill", "Anneal", "__version__"]
