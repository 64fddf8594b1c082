"""Progress bars only where someone watches them."""

from __future__ import annotations

import os
import sys

from tqdm import tqdm


def progress_bar(iterable=None, *, show: bool = True, **kwargs) -> tqdm:
    """tqdm's bar (``leave=False``) when ``show``, standard error is a terminal and ``TQDM_DISABLE`` is unset or 0;
    otherwise a silent one. A run whose output goes to a file (a cluster job, a pipe) gets no carriage returns and
    no escape codes in its log: the stages' one-line log records mark its progress instead."""
    hidden = not show or not sys.stderr.isatty() or os.environ.get("TQDM_DISABLE", "0") not in ("", "0")
    return tqdm(iterable, disable=hidden, leave=False, **kwargs)
