"""How the driving experiment writes its output files: each through a temporary file renamed into place.

Its own module because both the result files (:mod:`.results`) and the figures (:mod:`.figures`) are written
this way, so that an interrupted run never leaves a half-written table, figure or GIF behind.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any


def _atomic_write(path: Path, writer: Callable[[Any], None], binary: bool = False) -> None:
    """Write a file through a temporary file in the same folder, renamed into place.

    :param path: the target.
    :param writer: called with the open temporary file.
    :param binary: open it in binary mode.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", dir=path.parent)
    try:
        with os.fdopen(fd, "wb" if binary else "w", newline=None if binary else "") as fh:
            writer(fh)
        os.chmod(tmp, 0o644)  # mkstemp's 0600 would make results unreadable to others
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
