"""The data directory is 0700 and the station's files 0600, whatever the umask, and what an
older version left readable is narrowed (checked with ``os.stat``)."""

from __future__ import annotations

import os
import stat
from collections.abc import Iterator
from pathlib import Path

import pytest
from sqlalchemy import text

from server.db import make_engine, migrate
from server.private_files import PRIVATE_UMASK, make_files_private
from server.settings import DATABASE_FILENAME, SECRET_KEY_FILENAME, Settings


def _mode(path: Path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


@pytest.fixture
def station_defaults(monkeypatch: pytest.MonkeyPatch) -> None:
    """The data directory's own key and database, whatever the environment says."""
    monkeypatch.delenv("FES_SECRET_KEY", raising=False)
    monkeypatch.delenv("FES_DATABASE_URL", raising=False)


@pytest.fixture
def permissive_umask() -> Iterator[None]:
    """The umask of most shells (files 0644, directories 0755), restored afterwards."""
    before = os.umask(0o022)
    try:
        yield
    finally:
        os.umask(before)


@pytest.mark.usefixtures("permissive_umask", "station_defaults")
def test_a_new_data_directory_and_its_database_are_private(tmp_path: Path) -> None:
    settings = Settings(data_dir=tmp_path / "station" / "var")
    migrate(settings.database_url)
    engine = make_engine(settings.database_url)
    with engine.connect() as connection:  # WAL: the -wal and -shm files exist while open
        connection.execute(text("SELECT 1"))
        data_dir = settings.data_dir
        assert _mode(data_dir) == 0o700
        assert _mode(data_dir.parent) == 0o755  # a parent is not the station's to narrow
        database = data_dir / DATABASE_FILENAME
        files = [database, data_dir / SECRET_KEY_FILENAME, Path(f"{database}-wal")]
        files.append(Path(f"{database}-shm"))
        assert {path.name: _mode(path) for path in files} == {path.name: 0o600 for path in files}
    engine.dispose()


@pytest.mark.usefixtures("permissive_umask", "station_defaults")
def test_what_an_older_version_left_readable_is_narrowed(tmp_path: Path) -> None:
    data_dir = tmp_path / "var"
    data_dir.mkdir(mode=0o755)
    database = data_dir / DATABASE_FILENAME
    database.touch(mode=0o644)
    os.chmod(data_dir, 0o775)
    os.chmod(database, 0o664)
    settings = Settings(data_dir=data_dir)
    make_engine(settings.database_url).dispose()
    assert (_mode(data_dir), _mode(database)) == (0o700, 0o600)


@pytest.mark.usefixtures("permissive_umask")
def test_the_serve_umask_makes_every_new_file_private(tmp_path: Path) -> None:
    before = make_files_private()
    try:
        assert before == 0o022
        (tmp_path / "export").mkdir()
        (tmp_path / "export" / "session-1.csv").write_text("t,theta\n")
    finally:
        assert os.umask(before) == PRIVATE_UMASK
    assert _mode(tmp_path / "export") == 0o700
    assert _mode(tmp_path / "export" / "session-1.csv") == 0o600
