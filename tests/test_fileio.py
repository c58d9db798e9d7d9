"""keygnet.fileio: atomic writes with the user's umask, and the writability check made before long work."""

import os

import pytest

from keygnet.errors import ConfigError
from keygnet.fileio import atomic_path, check_writable, copy_file_atomic, write_json, write_text_atomic


@pytest.mark.parametrize("umask,mode", [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_atomic_writes_respect_the_umask(tmp_path, umask, mode):
    old = os.umask(umask)
    try:
        write_json(tmp_path / "a.json", {"x": 1})
        with atomic_path(tmp_path / "b.bin") as tmp:
            tmp.write_bytes(b"1")
    finally:
        os.umask(old)
    for name in ("a.json", "b.bin"):
        assert (tmp_path / name).stat().st_mode & 0o777 == mode
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json", "b.bin"]  # no temporary left


def test_check_writable_refuses_what_cannot_be_written_and_creates_nothing(tmp_path):
    f = tmp_path / "file.txt"
    f.write_text("x")
    with pytest.raises(ConfigError, match="not a folder"):
        check_writable(f / "out.npz")
    with pytest.raises(ConfigError, match="not a folder"):
        check_writable(f / "deeper" / "run", directory=True)
    with pytest.raises(ConfigError, match="is a folder"):
        check_writable(tmp_path)
    with pytest.raises(ConfigError, match="not a folder"):
        check_writable(f, directory=True)
    assert check_writable(tmp_path / "new" / "deep" / "out.npz") == tmp_path / "new" / "deep" / "out.npz"
    check_writable(tmp_path / "run", directory=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file.txt"]  # the check made nothing


def test_copy_file_atomic_leaves_an_identical_file_alone(tmp_path):
    src, dst = tmp_path / "src.ply", tmp_path / "out" / "dst.ply"
    src.write_bytes(b"ply\n" + bytes(range(256)))
    copy_file_atomic(src, dst)
    assert dst.read_bytes() == src.read_bytes()
    os.utime(dst, ns=(10**9, 10**9))  # a known mtime: a rewrite in place would change it
    inode = dst.stat().st_ino
    copy_file_atomic(src, dst)  # same bytes: not rewritten (a reader elsewhere keeps a whole file)
    assert dst.stat().st_ino == inode and dst.stat().st_mtime_ns == 10**9
    src.write_bytes(b"other")
    copy_file_atomic(src, dst)  # other bytes: replaced by a rename, never truncated in place
    assert dst.read_bytes() == b"other" and dst.stat().st_ino != inode
    assert sorted(p.name for p in dst.parent.iterdir()) == ["dst.ply"]


def test_write_text_atomic(tmp_path):
    p = write_text_atomic(tmp_path / "info.md", "# info\n")
    assert p.read_text() == "# info\n" and sorted(q.name for q in tmp_path.iterdir()) == ["info.md"]
