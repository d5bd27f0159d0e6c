"""Which kept takes the studio's Retrain trains on: a filter by outcome, assist mode and tag.

Each take is described once from its file's attributes (`crp.episode.read_meta`: no arrays read,
so a session of hundreds of takes is counted in well under a second) and cached by path; a take
is read again only if its file changed. A file that cannot be read is never selected and is
counted apart, with its reason, so the panel can say why a take was left out.

outcome: the take's `success` (the operator's Outcome mark, else a sim scene's verdict):
         "success", "failure", or "unmarked" when neither gave one.
modes:   every assist mode the take ran (its `assist_table`; older files: `assist_mode`).
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from crp.episode import ASSIST_MODES, parse_tags, read_meta
from crp.errors import EpisodeError
from hands.errors import CatStudioError

OUTCOMES = ("success", "failure", "unmarked")


class TakeFilterError(CatStudioError):
    """A filter that names an unknown outcome or mode, or tags a take cannot hold."""


@dataclass(frozen=True)
class TakeInfo:
    """What the filter looks at in one take file; `error` is set (and the rest empty) if unreadable."""

    path: Path
    outcome: str = "unmarked"
    modes: frozenset[str] = frozenset()
    tags: tuple[str, ...] = ()
    error: str = ""


def read_take(path: str | Path, hand: str | None = None) -> TakeInfo:
    path = Path(path)
    try:
        meta = read_meta(path, hand=hand)
    except EpisodeError as exc:
        return TakeInfo(path, error=str(exc).removeprefix(f"{path}: "))
    outcome = {True: "success", False: "failure", None: "unmarked"}[meta.success]
    modes = frozenset(m for m, _ in meta.assist_table) or frozenset([meta.assist_mode])
    return TakeInfo(path, outcome, modes, meta.tags)


@dataclass(frozen=True)
class TakeFilter:
    """Takes to train on (the defaults keep every take).

    outcomes:  the outcomes kept (OUTCOMES);
    modes:     a take is kept only if every mode it ran is one of these (ASSIST_MODES);
    with_tags: if any, a take must carry at least one of them;
    without_tags: a take carrying any of them is left out.
    """

    outcomes: frozenset[str] = frozenset(OUTCOMES)
    modes: frozenset[str] = frozenset(ASSIST_MODES)
    with_tags: tuple[str, ...] = ()
    without_tags: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "outcomes", frozenset(self.outcomes))
        object.__setattr__(self, "modes", frozenset(self.modes))
        for name, valid in (("outcomes", OUTCOMES), ("modes", ASSIST_MODES)):
            unknown = sorted(set(getattr(self, name)) - set(valid))
            if unknown:
                raise TakeFilterError(f"take filter: unknown {name} {unknown}; valid: {list(valid)}")

    @classmethod
    def from_text(
        cls, outcomes: Iterable[str], modes: Iterable[str], with_tags: str = "", without_tags: str = ""
    ) -> TakeFilter:
        """From the panel: tag fields as comma-separated text ("slip, retry")."""
        try:
            tags = parse_tags(with_tags), parse_tags(without_tags)
        except EpisodeError as exc:
            raise TakeFilterError(f"take filter: {exc}") from None
        return cls(frozenset(outcomes), frozenset(modes), *tags)

    def describe(self) -> str:
        """ "outcome success or unmarked · modes Retargeting · with tag slip · without tag retry"."""
        parts = [
            "outcome " + (" or ".join(o for o in OUTCOMES if o in self.outcomes) or "none ticked"),
            "modes " + (", ".join(m for m in ASSIST_MODES if m in self.modes) or "none ticked"),
        ]
        if self.with_tags:
            parts.append("with a tag of " + ", ".join(self.with_tags))
        if self.without_tags:
            parts.append("without " + ", ".join(self.without_tags))
        return " · ".join(parts)

    def matches(self, take: TakeInfo) -> bool:
        if take.error or take.outcome not in self.outcomes or not take.modes <= self.modes:
            return False
        if self.with_tags and not set(self.with_tags) & set(take.tags):
            return False
        return not set(self.without_tags) & set(take.tags)


@dataclass(frozen=True)
class Selection:
    """The outcome of a filter over the kept takes."""

    selected: tuple[Path, ...]
    total: int  # kept takes whose files still exist
    unreadable: tuple[TakeInfo, ...] = field(default=())

    def summary(self) -> str:
        bad = (
            f" ({len(self.unreadable)} unreadable: {self.unreadable[0].path.name})" if self.unreadable else ""
        )
        return f"{len(self.selected)} of {self.total} kept takes selected{bad}"


class TakeIndex:
    """A cache of `TakeInfo` by path (re-read when a file's size or mtime changes)."""

    def __init__(self, hand: str | None = None):
        self.hand = hand
        self._cache: dict[Path, tuple[tuple[int, int], TakeInfo]] = {}

    def info(self, path: Path) -> TakeInfo | None:
        """None when the file is gone (deleted since it was kept)."""
        try:
            st = os.stat(path)
        except FileNotFoundError:
            return None
        key = (st.st_size, st.st_mtime_ns)
        hit = self._cache.get(path)
        if hit is None or hit[0] != key:
            hit = (key, read_take(path, self.hand))
            self._cache[path] = hit
        return hit[1]

    def select(self, paths: Sequence[str | Path], flt: TakeFilter) -> Selection:
        infos = [i for i in (self.info(Path(p).resolve()) for p in paths) if i is not None]
        return Selection(
            selected=tuple(i.path for i in infos if flt.matches(i)),
            total=len(infos),
            unreadable=tuple(i for i in infos if i.error),
        )
