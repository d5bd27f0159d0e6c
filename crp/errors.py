"""Typed errors of the learning core; all derive from `CatStudioError`."""

from __future__ import annotations

from hands.errors import CatStudioError


class CheckpointError(CatStudioError):
    """A checkpoint file is missing, unreadable, malformed or too large."""


class CheckpointMismatchError(CheckpointError):
    """A checkpoint was made for another hand, joint order or observation layout."""


class TrainError(CatStudioError):
    """Training cannot start or go on (bad config, empty split, diverged loss)."""


class PolicyError(CatStudioError):
    """The runtime policy got a bad input or produced a non-finite CRP; the caller should hold the hand."""
