"""The progress model's error: one layer of the mcapprog hierarchy (`mcaptools.errors`).

A lower layer's error (an `EpisodeError` reading an episode, a `RulesError` loading a start
rule) goes through the progress model as it is, not re-wrapped: every layer's error is a
`McapprogError` with the same path and cause, and `mcaptools.errors.user_errors` prints any of
them as the same one line (`error: <path>: <cause>`). A `ModelError` wraps one only where it adds
something (the camera and frame of an undecodable JPEG, the episode of a rule's failure).
"""

from __future__ import annotations

from mcaptools.errors import McapprogError


class ModelError(McapprogError):
    """Training, evaluation or prediction failed (bad run dir, checkpoint, weights, data)."""
