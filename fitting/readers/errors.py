"""Where a record came from, the error raised for bad annotation input, and per-record failures.

Every reader reports bad input as an :class:`AnnotationError` whose message starts with the
record's :class:`Source` (file, section and index), e.g.
``data/ann.json: annotations[3] (id 129): keypoint 5 (left_shoulder): coordinate is NaN``.
With ``errors="collect"`` the readers turn each such error into a :class:`Failure` and go on
with the next record (see :class:`ErrorPolicy`).
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, NamedTuple

__all__ = ["AnnotationError", "ErrorPolicy", "Failure", "ImageCheckError", "Source"]

logger = logging.getLogger("fitting.readers")

ErrorMode = Literal["raise", "collect"]


@dataclass(frozen=True)
class Source:
    """Location of one record in an annotation file.

    Attributes:
        file: the annotation file.
        index: 0-based position of the record in its list (None: the file as a whole).
        section: name of that list inside the file (``"annotations"``, ``"people"``, ...);
            None for files whose top level is the record list (``"record 3"``).
        detail: extra words for people (annotation id, image name).
    """

    file: Path
    index: int | None = None
    section: str | None = None
    detail: str | None = None

    def __str__(self) -> str:
        text = str(self.file)
        if self.index is not None:
            text += f": {self.section}[{self.index}]" if self.section else f": record {self.index}"
        elif self.section:
            text += f": {self.section}"
        if self.detail:
            text += f" ({self.detail})"
        return text


class AnnotationError(ValueError):
    """Bad annotation input; the message names the file and the record.

    Attributes:
        reason: what is wrong, without the location.
        source: where (None only while a helper that does not know the record raises it; the
            reader attaches the record's source before it reaches the caller).
    """

    def __init__(self, reason: str, source: Source | None = None) -> None:
        self.reason = reason
        self.source = source
        super().__init__(f"{source}: {reason}" if source is not None else reason)

    def __reduce__(self):  # keep (reason, source) through pickling (multiprocessing workers)
        return (type(self), (self.reason, self.source))

    def located(self, source: Source) -> AnnotationError:
        """This error with ``source`` attached (itself when it already has one)."""
        return self if self.source is not None else type(self)(self.reason, source)


class ImageCheckError(AnnotationError):
    """An instance's image is missing, unreadable, or not the size the annotation states."""


class Failure(NamedTuple):
    """A record that could not be read (``errors="collect"``): ``(source, reason)``."""

    source: Source
    reason: str

    def __str__(self) -> str:
        return f"{self.source}: {self.reason}"


# Built-in exceptions a malformed record (wrong JSON types, missing keys) raises inside a parser;
# they are reported as AnnotationError of that record instead of ending the whole run.
_MALFORMED = (KeyError, TypeError, ValueError, IndexError, AttributeError)


@dataclass
class ErrorPolicy:
    """Raise at the first bad record (``"raise"``) or collect the failures (``"collect"``)."""

    mode: ErrorMode = "raise"
    failures: list[Failure] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.mode not in ("raise", "collect"):
            raise ValueError(f"errors must be 'raise' or 'collect', got {self.mode!r}")

    def fail(self, error: AnnotationError, source: Source) -> None:
        """Raise ``error`` located at ``source``, or record it as a failure."""
        error = error.located(source)
        if self.mode == "raise":
            raise error
        assert error.source is not None
        self.failures.append(Failure(error.source, error.reason))
        logger.debug("skipped %s", error)

    @contextmanager
    def guard(self, source: Source) -> Iterator[None]:
        """Run one record's parsing; bad input is raised or recorded against ``source``."""
        try:
            yield
        except AnnotationError as err:
            self.fail(err, source)
        except _MALFORMED as err:
            wrapped = AnnotationError(f"malformed record ({type(err).__name__}: {err})", source)
            if self.mode == "raise":
                raise wrapped from err
            self.fail(wrapped, source)
