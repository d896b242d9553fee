"""Output folders: never overwrite a previous run silently."""

from __future__ import annotations

from pathlib import Path

from treeslam.errors import OutputExistsError


def prepare_output_dir(path: str | Path, force: bool = False) -> Path:
    """Create ``path`` for a new run; refuse a non-empty folder unless ``force``."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise OutputExistsError(f"{path} exists and is not a folder")
    if path.is_dir() and any(path.iterdir()) and not force:
        raise OutputExistsError(f"{path} already holds a run; choose another --out or pass --force to overwrite")
    path.mkdir(parents=True, exist_ok=True)
    return path
