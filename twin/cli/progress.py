"""The terminal progress bar of the ``pcnl-twin`` subcommands (tqdm on stderr).

Domain code reports progress through an ``on_progress(done, total)`` callback
and draws nothing; a subcommand passes a :class:`ProgressBar` as that callback.
"""

from __future__ import annotations

import sys

from tqdm import tqdm


class ProgressBar:
    """An ``on_progress(done, total)`` callback that draws one tqdm bar.

    The bar appears at the first call (a field found in the cache, which is never
    baked, draws nothing) and closes when ``done`` reaches ``total``. Use it as a
    context manager to close a bar that an exception left unfinished.
    """

    def __init__(self, label: str, unit: str = "it", stream=None):
        self.label = label
        self.unit = unit
        self.stream = stream if stream is not None else sys.stderr
        self._bar: tqdm | None = None

    def __call__(self, done: int, total: int) -> None:
        if self._bar is None:
            self._bar = tqdm(total=total, desc=self.label, unit=self.unit, file=self.stream)
        elif self._bar.total != total:
            self._bar.total = total
        self._bar.update(done - self._bar.n)
        if done >= total:
            self.close()

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def __enter__(self) -> ProgressBar:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
