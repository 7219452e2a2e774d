"""Progress bars (with ETA) and stage logging, rank 0 only."""

from __future__ import annotations

import logging
import os
import sys
from collections.abc import Iterable
from typing import Any, TypeVar

from tqdm.auto import tqdm

T = TypeVar("T")


def is_main_process() -> bool:
    return int(os.environ.get("RANK", "0")) == 0


def bar(iterable: Iterable[T] | None = None, *, total: int | None = None, desc: str = "",
        unit: str = "it", **kwargs: Any) -> tqdm:
    """A tqdm bar on stderr, silent on ranks other than 0 and when WAM4D_QUIET is set."""
    disable = not is_main_process() or bool(os.environ.get("WAM4D_QUIET"))
    return tqdm(iterable, total=total, desc=desc, unit=unit, disable=disable, file=sys.stderr,
                dynamic_ncols=True, mininterval=0.5, **kwargs)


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
