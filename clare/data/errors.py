"""The one error type for bad demonstration data, with a machine-readable code."""

from __future__ import annotations


class DatasetError(ValueError):
    """Raised when demonstration data cannot be used; ``code`` is stable, ``str(error)`` names the problem.

    Codes in use: ``schema_mismatch`` (shape, dtype or missing feature), ``non_finite`` (NaN or inf),
    ``empty`` (no episodes or zero-length episodes), ``corrupt_file`` (unreadable file or layout),
    ``unsafe_archive`` (path traversal, links, special files), ``too_large`` (size limits).
    """

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code
        self.message = message
