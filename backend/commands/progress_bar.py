"""A terminal progress bar fed by the pipeline's ``progress(stage, fraction)`` callbacks."""

from __future__ import annotations

import sys
from types import TracebackType

from tqdm import tqdm


class ProgressBar:
    """Context manager; call it as a :data:`pipeline.progress.ProgressCallback`."""

    def __init__(self, title: str):
        self._title = title
        self._bar = tqdm(
            total=1000, desc=title, bar_format="{desc} {percentage:3.0f}%|{bar}| [{elapsed}]", file=sys.stderr
        )

    def __call__(self, stage: str, fraction: float) -> None:
        self._bar.set_description_str(f"{self._title} · {stage:<12}", refresh=False)
        self._bar.n = int(round(1000 * fraction))
        self._bar.refresh()

    def __enter__(self) -> ProgressBar:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self._bar.close()
