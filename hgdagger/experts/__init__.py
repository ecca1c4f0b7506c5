"""Scripted experts that read the simulator's privileged state."""

from hgdagger.experts.folding import ExpertConfig, FoldingExpert

__all__ = ["ExpertConfig", "FoldingExpert"]
