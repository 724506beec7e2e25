"""Writing a file or a directory so that readers see the old one or the new one, never half of either.

A capture, a registration result and a stored upload are each built in a staging
directory beside their destination (the same file system, so a rename is atomic) and
renamed into place. A crash or an error midway leaves the destination as it was and,
at worst, a hidden ``.<name>.*`` staging leftover.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path


@contextlib.contextmanager
def staging_directory(dest: Path) -> Iterator[Path]:
    """A new empty directory beside ``dest`` to build its content in; removed on exit.

    Why beside: ``os.replace`` is atomic only within one file system. The directory is
    hidden (``.<name>.*``), and ``0o755`` rather than mkdtemp's private mode, because it
    may itself become the published directory.

    Raises:
        OSError: when the directory cannot be made (no permission, a full disk).
    """
    tmp = Path(tempfile.mkdtemp(prefix=f".{dest.name}.", dir=dest.parent))
    try:
        os.chmod(tmp, 0o755)
        yield tmp
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def replace_atomically(staged: Path, dest: Path) -> None:
    """Move ``staged`` (a file or a directory) onto ``dest``.

    A directory cannot be renamed over a non-empty one, so an existing ``dest`` is first
    moved aside and removed only once the new one is in place; if the move fails, the
    old ``dest`` is put back. Both paths must be on one file system.
    """
    if not dest.exists():
        os.replace(staged, dest)
        return
    old = dest.with_name(f".{dest.name}.old-{os.getpid()}")
    os.replace(dest, old)
    try:
        os.replace(staged, dest)
    except OSError:
        os.replace(old, dest)
        raise
    if old.is_dir():
        shutil.rmtree(old, ignore_errors=True)
    else:
        old.unlink(missing_ok=True)
