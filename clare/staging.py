"""Directories and files that appear whole or not at all, with the permissions any other output has.

``tempfile`` makes its directories and files private (0700 / 0600); what is staged with it and then
renamed into place is given the mode a plain ``mkdir`` or ``open`` would give (``make_readable``), so
a dataset, checkpoint or results file is as readable as everything else its command writes.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


@contextmanager
def staged_directory(target: Path) -> Iterator[Path]:
    """A fresh directory beside ``target`` to fill; it becomes ``target`` (which must be absent or an
    empty directory) only when the block succeeds, and is removed otherwise, so no reader ever sees
    a half-written checkpoint, dataset or extraction."""
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{target.name}.partial-", dir=target.parent))
    try:
        yield staging
        make_readable(staging)
        if target.exists():
            target.rmdir()
        os.rename(staging, target)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise


def _umask() -> int:
    current = os.umask(0o022)
    os.umask(current)
    return current


def make_readable(path: Path) -> None:
    """Set ``path`` (a file, or a directory) to 0666 / 0777 less the process's umask."""
    path = Path(path)
    os.chmod(path, (0o777 if path.is_dir() else 0o666) & ~_umask())
