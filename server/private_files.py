"""The station's data is for the account that runs it alone: the data directory 0700, its files
(the SQLite database and its journal, the secret key) 0600, and whatever else the server
writes (exports, the journal files SQLite makes) private through the process's umask.

A leaf module (the settings, the engine and the serve command use it). What existed before is
narrowed too (group and other permissions removed, nothing else changed), so that a station
upgraded from a version that left them readable is private from its next start.
"""

from __future__ import annotations

import logging
import os
import stat
from pathlib import Path

logger = logging.getLogger(__name__)

PRIVATE_DIRECTORY_MODE = 0o700
PRIVATE_FILE_MODE = 0o600
PRIVATE_UMASK = 0o077
"""Nothing the process creates is readable, writable or searchable by group or others."""


def make_files_private() -> int:
    """Make every file and directory this process creates from now on private (the umask);
    returns the umask before (the serve command sets it once, at start)."""
    return os.umask(PRIVATE_UMASK)


def private_directory(path: Path) -> Path:
    """``path`` as a directory only its owner may use: created 0700 (with its missing
    parents, which get the usual mode), an existing one narrowed."""
    path.mkdir(mode=PRIVATE_DIRECTORY_MODE, parents=True, exist_ok=True)
    narrow(path)
    return path


def private_file(path: Path) -> Path:
    """``path`` as a file only its owner may read and write: created empty with mode 0600 if
    missing (so that what opens it next, e.g. SQLite, keeps that mode), an existing one
    narrowed."""
    os.close(os.open(path, os.O_WRONLY | os.O_CREAT, PRIVATE_FILE_MODE))
    narrow(path)
    return path


def narrow(path: Path) -> None:
    """Take group and other permissions from ``path``, if it has any (a warning if it cannot
    be done, e.g. another user's file: the station still runs)."""
    mode = stat.S_IMODE(path.stat().st_mode)
    if mode & PRIVATE_UMASK:
        try:
            path.chmod(mode & ~PRIVATE_UMASK)
        except OSError as error:
            logger.warning("%s stays readable by others (mode %o): %s", path, mode, error)
        else:
            logger.warning("%s was readable by others (mode %o); now private", path, mode)
