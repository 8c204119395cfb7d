"""Evaluation: metrics and figures (SPEC §10)."""
