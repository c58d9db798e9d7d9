"""Small I/O helpers: atomic writes (with the user's umask), a writability check, JSON reading with clear errors."""

from __future__ import annotations

import json
import os
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from .errors import ConfigError, DataError


def current_umask() -> int:
    """The process's umask (read by setting and restoring it)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


@contextmanager
def atomic_path(path: str | Path, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path beside `path`; rename it onto `path` only if the block succeeds.

    The file ends with the permissions a plain open() would give it (0o666 minus the umask), not mkstemp's 0o600."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix or path.suffix or ".tmp", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        if tmp_path.exists():
            os.chmod(tmp_path, 0o666 & ~current_umask())
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def check_writable(path: str | Path, directory: bool = False) -> Path:
    """Raise ConfigError unless `path` (a file, or a folder when `directory`) can be written, before any long work.

    The path itself may not exist yet; its nearest existing ancestor must be a folder in which a file can be created
    (tried for real: a temporary file is made and removed, so read-only file systems and permissions are caught).
    Nothing is left behind, not even the missing parent folders."""
    path = Path(path)
    if path.exists():
        if directory and not path.is_dir():
            raise ConfigError(f"{path}: cannot write the output folder here: it exists and is not a folder")
        if not directory and path.is_dir():
            raise ConfigError(f"{path}: cannot write the output file here: it is a folder")
    probe = path if directory and path.is_dir() else path.parent
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if not probe.is_dir():
        raise ConfigError(f"{path}: cannot write here: {probe} is not a folder")
    try:
        fd, tmp = tempfile.mkstemp(prefix=".keygnet-write-check.", dir=probe)
        os.close(fd)
        os.unlink(tmp)
    except OSError as exc:
        raise ConfigError(f"{path}: cannot write here ({probe}: {exc.strerror or exc})") from None
    return path


def json_default(obj: Any) -> Any:
    """`default=` for json.dump: numpy arrays and scalars as lists and numbers, paths as strings."""
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        return float(obj)
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def write_json(path: str | Path, data: Any, indent: int | None = 2) -> Path:
    """Write JSON atomically (numpy arrays and scalars allowed)."""
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(data, indent=indent, default=json_default) + "\n")
    return path


def read_json(path: str | Path) -> Any:
    """Read a JSON file; a missing or malformed file raises DataError naming it."""
    path = Path(path)
    if not path.is_file():
        raise DataError(path, "file not found")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise DataError(path, f"malformed JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})") from None
    except UnicodeDecodeError:
        raise DataError(path, "not a text file (cannot decode as UTF-8)") from None


def write_text_atomic(path: str | Path, text: str) -> Path:
    """Write a text file atomically: a reader in another process sees the old file or the new one, never a part."""
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return path


def copy_file_atomic(src: str | Path, dst: str | Path) -> Path:
    """Copy src to dst atomically; an existing dst with the same bytes is left as it is (a resumed job that copies
    again never rewrites a file that another process may be reading)."""
    import filecmp
    import shutil

    src, dst = Path(src), Path(dst)
    if dst.is_file() and filecmp.cmp(src, dst, shallow=False):
        return dst
    with atomic_path(dst) as tmp:
        shutil.copyfile(src, tmp)
    return dst


def save_npz_atomic(path: str | Path, **arrays: np.ndarray) -> Path:
    """Write an uncompressed .npz atomically."""
    path = Path(path)
    with atomic_path(path, suffix=".npz") as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)
    return path
