"""Hand descriptions, the `Hand` interface and its backends."""

from hands.base import Hand, HandState
from hands.errors import CatStudioError, HandError, SpecMismatchError, UnknownHandError
from hands.spec import HANDS, HandSpec, get_hand

__all__ = [
    "HANDS",
    "CatStudioError",
    "Hand",
    "HandError",
    "HandSpec",
    "HandState",
    "SpecMismatchError",
    "UnknownHandError",
    "get_hand",
]
