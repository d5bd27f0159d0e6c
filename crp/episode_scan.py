"""Many episode files at once: the one check that `cat-studio inspect`, training
(`crp.data.build_dataset`, `cat-studio train`) and the studio's Retrain share.

Each file goes through `crp.episode.read_episode`, the schema's validation; a file that fails is an
`InvalidEpisode` with the reason, so one bad file never hides the others: callers list every
invalid file, then refuse (`InvalidEpisodesError`) or, when asked to, go on without them and say
how many they left out.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from crp.episode import Episode, read_episode
from crp.errors import EpisodeError


@dataclass(frozen=True)
class InvalidEpisode:
    """A file that is not a valid episode; reason: the EpisodeError's message without the path;
    error: that EpisodeError (its type says which check failed), None for a file never read."""

    path: Path
    reason: str
    error: EpisodeError | None = field(default=None, compare=False)

    def __str__(self) -> str:
        return f"INVALID {self.path}: {self.reason}"


class InvalidEpisodesError(EpisodeError):
    """Some of the episode files given are invalid; `invalid` lists every one with its reason."""

    def __init__(self, invalid: Sequence[InvalidEpisode], total: int):
        self.invalid, self.total = tuple(invalid), int(total)
        first = self.invalid[0]
        more = f" (and {len(self.invalid) - 1} more)" if len(self.invalid) > 1 else ""
        super().__init__(
            f"{len(self.invalid)} of {total} episode files are invalid: {first.path}: {first.reason}{more}"
        )


def _reason(exc: EpisodeError, path: Path) -> str:
    text = str(exc)
    prefix = f"{path}: "
    return text[len(prefix) :] if text.startswith(prefix) else text


def scan_episodes(files: Sequence[str | Path], hand: str | None = None) -> Iterator[Episode | InvalidEpisode]:
    """Yield, per file in order, its `Episode` (read_episode) or an `InvalidEpisode` saying why not.

    One file at a time, so a folder of any size is checked in the memory of one episode."""
    for path in map(Path, files):
        try:
            yield read_episode(path, hand=hand)
        except EpisodeError as exc:
            yield InvalidEpisode(path, _reason(exc, path), exc)


__all__ = ["InvalidEpisode", "InvalidEpisodesError", "scan_episodes"]
