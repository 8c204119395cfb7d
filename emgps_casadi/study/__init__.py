"""The reproduction study (SPEC §10): every variant on the same seeds and test set, one summary and report."""

from .config import StudyConfig
from .reproduce import reproduce
from .variants import PAPER_VARIANTS, VARIANTS, Variant, variant

__all__ = ["PAPER_VARIANTS", "StudyConfig", "VARIANTS", "Variant", "reproduce", "variant"]
