"""The error of checkpoints and exports, torch-free so a caller can name it without loading the model."""

from __future__ import annotations


class CheckpointError(ValueError):
    """A checkpoint directory that is missing, incomplete or does not fit the model."""
