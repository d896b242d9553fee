"""Progress reporting without printing from library code.

Library functions take an optional ``on_progress(done, total)`` callback; the
CLI passes one made by ``progress_bar`` (tqdm on stderr).
"""

from __future__ import annotations

import sys
from contextlib import contextmanager
from typing import Callable, Iterator

ProgressCallback = Callable[[int, int], None]


@contextmanager
def progress_bar(desc: str, unit: str = "it", enabled: bool = True) -> Iterator[ProgressCallback]:
    """Yield an ``on_progress(done, total)`` callback that drives a tqdm bar on stderr.

    The bar appears on the first call, so several bars can be prepared at once
    and show up one after the other as their stages start.
    """
    from tqdm import tqdm

    bars = []

    def update(done: int, total: int) -> None:
        if not bars:
            # redraw often on a terminal, rarely into a log file
            interval = 0.2 if sys.stderr.isatty() else 10.0
            bars.append(tqdm(desc=desc, unit=unit, disable=not enabled, dynamic_ncols=True, leave=True, mininterval=interval))
        bar = bars[0]
        if total and bar.total != total:
            bar.total = total
        bar.update(done - bar.n)  # honours mininterval, unlike refresh()

    try:
        yield update
    finally:
        for bar in bars:
            bar.close()
