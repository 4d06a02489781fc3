import os
import stat

import pytest

from sequences.files import atomic_write, atomic_write_text


def test_atomic_write_replaces_whole_file_with_default_permissions(tmp_path):
    path = atomic_write_text(tmp_path / "a.txt", "one")
    assert path.read_text() == "one"
    mode = stat.S_IMODE(os.stat(path).st_mode)
    umask = os.umask(0)
    os.umask(umask)
    assert mode == 0o666 & ~umask
    atomic_write_text(path, "two")
    assert path.read_text() == "two" and [p.name for p in tmp_path.iterdir()] == ["a.txt"]


def test_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    path = atomic_write_text(tmp_path / "a.txt", "precious")

    def half_then_fail(tmp):
        tmp.write_text("half")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        atomic_write(path, half_then_fail)
    assert path.read_text() == "precious" and [p.name for p in tmp_path.iterdir()] == ["a.txt"]
