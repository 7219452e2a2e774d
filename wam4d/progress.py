"""Progress bars (with ETA) and stage logging, rank 0 only.

tqdm is imported when the first bar is made; where it is not installed (a bare
GPU machine running ``benchmarks/gpu_check.py``) bars are silent and that is
logged once."""

from __future__ import annotations

import logging
import os
import sys
from collections.abc import Iterable
from typing import TYPE_CHECKING, Any, TypeVar

if TYPE_CHECKING:
    from tqdm import tqdm

T = TypeVar("T")


def is_main_process() -> bool:
    return int(os.environ.get("RANK", "0")) == 0


def bar(iterable: Iterable[T] | None = None, *, total: int | None = None, desc: str = "",
        unit: str = "it", **kwargs: Any) -> tqdm:
    """A tqdm bar on stderr, silent on ranks other than 0 and when WAM4D_QUIET is set."""
    disable = not is_main_process() or bool(os.environ.get("WAM4D_QUIET"))
    try:
        from tqdm.auto import tqdm
    except ModuleNotFoundError as err:
        if err.name != "tqdm":
            raise
        return _silent_bar(iterable, total)
    return tqdm(iterable, total=total, desc=desc, unit=unit, disable=disable, file=sys.stderr,
                dynamic_ncols=True, mininterval=0.5, **kwargs)


class _SilentBar:
    """What the code uses of a tqdm bar, doing nothing (tqdm is not installed)."""

    def __init__(self, iterable: Iterable[Any] | None, total: int | None):
        self.iterable, self.total, self.n = iterable, total, 0

    def __iter__(self) -> Any:
        return iter(self.iterable if self.iterable is not None else ())

    def __enter__(self) -> _SilentBar:
        return self

    def __exit__(self, *exc: object) -> None:
        return None

    def update(self, n: int = 1) -> None:
        self.n += n

    def set_postfix(self, *args: Any, **kwargs: Any) -> None:
        return None

    def close(self) -> None:
        return None


_warned: set[str] = set()


def _silent_bar(iterable: Iterable[Any] | None, total: int | None) -> Any:
    if "tqdm" not in _warned:
        _warned.add("tqdm")
        get_logger("wam4d").warning("tqdm is not installed: progress bars are off")
    return _SilentBar(iterable, total)


def get_logger(name: str) -> logging.Logger:
    logger = logging.getLogger(name)
    if not logging.getLogger("wam4d").handlers:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("[%(name)s] %(message)s"))
        root = logging.getLogger("wam4d")
        root.addHandler(handler)
        root.setLevel(logging.INFO if is_main_process() else logging.WARNING)
        root.propagate = False  # a library that configures the root logger would print twice
    return logger
