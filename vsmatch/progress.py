"""Progress bars for stages that report ``(label, done, total)``: one rich bar per label.

Long stages below the CLI (guided matching, the mapper, the pair labelling of ``vsmatch
adapt``) take a plain callback ``progress(label, done, total)`` and know nothing of rich;
:func:`label_progress` turns those calls into bars, one per label, in the order the labels
first appear.
"""
from __future__ import annotations

from collections.abc import Callable
from typing import Any

LabelCallback = Callable[[str, int, int], None]


def label_progress(enabled: bool, console=None) -> tuple[Any, LabelCallback]:
    """(rich ``Progress``, callback). Use the Progress as a context manager around the work;
    with ``enabled`` False it draws nothing and the callback costs almost nothing."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    bar = Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                   TimeRemainingColumn(), console=console, disable=not enabled)
    tasks: dict[str, Any] = {}

    def cb(label: str, i: int, n: int) -> None:
        if label not in tasks:
            tasks[label] = bar.add_task(label, total=n)
        bar.update(tasks[label], completed=i, total=n)

    return bar, cb
