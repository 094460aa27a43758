"""Files a reader never sees half-written: write beside the target, then rename over it."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path


def write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def write_json_atomic(path: Path, data) -> None:
    write_atomic(path, json.dumps(data, indent=2) + "\n")


def copy_atomic(source: Path, target: Path) -> None:
    """Copy a file or a folder to `target`, which is never seen half-written: a reader finds the
    old one or the new one (a folder's swap leaves it missing only between two renames)."""
    staged, old = target.with_name(f".{target.name}.tmp"), target.with_name(f".{target.name}.old")
    for leftover in (staged, old):
        shutil.rmtree(leftover, ignore_errors=True) if leftover.is_dir() else leftover.unlink(missing_ok=True)
    if source.is_dir():
        shutil.copytree(source, staged)
        if target.exists():
            target.replace(old)
        staged.replace(target)
        shutil.rmtree(old, ignore_errors=True)
    else:
        shutil.copyfile(source, staged)
        staged.replace(target)
