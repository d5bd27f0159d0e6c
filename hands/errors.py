"""Typed errors. `CatStudioError` is the base of every error the project raises on purpose."""


class CatStudioError(Exception):
    """Base of the project's own errors."""


class UnknownHandError(CatStudioError, KeyError):
    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0])


class HandError(CatStudioError):
    """A hand backend failed (lost motor, bad reply, wrong model)."""


class SpecMismatchError(HandError):
    """A model, driver or file disagrees with the HandSpec (names, order, ranges)."""
