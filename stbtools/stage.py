"""What a folder runner returns when it writes a summary: every sample's outcome and the summary,
typed (:mod:`stbtools.io.documents`), so that a caller (the CLI) formats it without reading the
folder back."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Generic, TypeVar

from stbtools.batch import Outcome

S = TypeVar("S")


@dataclass(frozen=True)
class StageRun(Generic[S]):
    """``outcomes``: one per sample, in order; ``summary``: the stage's summary document."""

    outcomes: list[Outcome]
    summary: S
