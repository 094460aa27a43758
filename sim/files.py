"""Files a reader never sees half-written, and their hashes: the one implementation, at the bottom
of the import chain (sim/) so that every layer may use it (demos, checkpoints, results, figures).

A file is written beside its target under a temporary name and renamed over it; a folder is
staged the same way and swapped in by renames. A failure leaves the old one (or none) and no
temporary behind.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


def file_sha256(path: str | os.PathLike) -> str:
    """SHA-256 of a file, read in 1 MiB blocks."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for chunk in iter(lambda: handle.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


@contextmanager
def atomic_file(path: str | os.PathLike) -> Iterator[Path]:
    """Yields a temporary path beside `path` to write; on success it is renamed over `path`, on an
    error removed. The folder is made as needed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(handle)
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


@contextmanager
def atomic_folder(path: str | os.PathLike) -> Iterator[Path]:
    """Yields a temporary folder beside `path` to fill; on success it replaces `path` (removed
    first if there), on an error it is removed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    old = path.with_name(f".{path.name}.old")
    try:
        yield tmp
        shutil.rmtree(old, ignore_errors=True)
        if path.exists():
            path.replace(old)  # the old one out of the way, the new one in: missing only between two renames
        os.rename(tmp, path)
        shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def write_atomic(path: str | os.PathLike, text: str) -> None:
    with atomic_file(path) as tmp:
        tmp.write_text(text)


def write_json_atomic(path: str | os.PathLike, data) -> None:
    write_atomic(path, json.dumps(data, indent=2) + "\n")


def copy_atomic(source: Path, target: Path) -> None:
    """Copy a file or a folder to `target`, which is never seen half-written: a reader finds the
    old one or the new one (a folder's swap leaves it missing only between two renames)."""
    source, target = Path(source), Path(target)
    if source.is_dir():
        with atomic_folder(target) as staged:
            shutil.copytree(source, staged, dirs_exist_ok=True)
    else:
        with atomic_file(target) as staged:
            shutil.copyfile(source, staged)
