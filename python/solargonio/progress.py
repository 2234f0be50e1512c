"""Progress reporting for long stages (tqdm), silenced in tests and with --json."""

from __future__ import annotations

import os
import sys
from collections.abc import Iterable, Iterator
from typing import TypeVar

from tqdm import tqdm

T = TypeVar("T")

_enabled = True


def set_enabled(enabled: bool) -> None:
    """Turn progress bars on or off for this process (the CLI turns them off for --json)."""
    global _enabled
    _enabled = enabled


def enabled() -> bool:
    """Whether bars are shown: on unless disabled or SOLARGONIO_NO_PROGRESS is set."""
    return _enabled and not os.environ.get("SOLARGONIO_NO_PROGRESS")


def progress(
    iterable: Iterable[T], desc: str, total: int | None = None, unit: str = "it"
) -> Iterator[T]:
    """Wrap ``iterable`` in a progress bar on stderr labelled ``desc``."""
    return iter(
        tqdm(
            iterable,
            desc=desc,
            total=total,
            unit=unit,
            disable=not enabled(),
            file=sys.stderr,
            leave=False,
        )
    )


def stage_bar(desc: str, total: int, unit: str = "it") -> tqdm:
    """A manual progress bar (call ``.update(n)``) for work done in chunks."""
    return tqdm(
        desc=desc, total=total, unit=unit, disable=not enabled(), file=sys.stderr, leave=False
    )
