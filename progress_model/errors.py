"""The progress model's error: one layer of the mcapprog hierarchy (`mcaptools.errors`)."""

from __future__ import annotations

from mcaptools.errors import McapprogError


class ModelError(McapprogError):
    """Training, evaluation or prediction failed (bad run dir, checkpoint, weights, data)."""
