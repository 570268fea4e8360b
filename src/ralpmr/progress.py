"""Progress reporting: a bar in an interactive terminal, silence elsewhere."""

from __future__ import annotations

import sys
from collections.abc import Iterable, Iterator
from typing import TypeVar

T = TypeVar("T")

_enabled: bool | None = None

#: Seconds of work before a bar appears: a one-second capture flashed a bar that said nothing.
SHOW_AFTER_S = 1.0


def set_enabled(enabled: bool | None) -> None:
    """Force progress bars on/off (``None`` → only when stderr is a terminal)."""
    global _enabled
    _enabled = enabled


def is_enabled() -> bool:
    return sys.stderr.isatty() if _enabled is None else _enabled


def progress(iterable: Iterable[T], desc: str = "", total: int | None = None) -> Iterator[T]:
    """Wrap *iterable* in a tqdm bar on stderr when progress display is enabled."""
    if not is_enabled():
        yield from iterable
        return
    from tqdm import tqdm

    yield from tqdm(
        iterable, desc=desc, total=total, leave=False, file=sys.stderr, dynamic_ncols=True, delay=SHOW_AFTER_S
    )


class Steps:
    """A bar over named pipeline steps: ``with Steps(["a", "b"]) as s: s.next("a")``.

    *names* may be a count where the steps are many and alike (a training's epochs); each
    :meth:`next` still names the one done.
    """

    def __init__(self, names: list[str] | int, desc: str = "", callback=None):
        self.names = [""] * names if isinstance(names, int) else list(names)
        self.desc = desc
        self.callback = callback  # called as callback(step_name, fraction_done), e.g. by a Prefect flow
        self._bar = None
        self._done = 0

    def __enter__(self) -> Steps:
        if is_enabled():
            from tqdm import tqdm

            self._bar = tqdm(total=len(self.names), desc=self.desc, leave=False, file=sys.stderr, delay=SHOW_AFTER_S)
        return self

    def next(self, name: str) -> None:
        self._done += 1
        if self.callback is not None:
            self.callback(name, self._done / max(len(self.names), 1))
        if self._bar is not None:
            self._bar.set_postfix_str(name, refresh=False)  # update() draws it, once SHOW_AFTER_S has passed
            self._bar.update(1)

    def __exit__(self, *exc) -> None:
        if self._bar is not None:
            self._bar.close()
