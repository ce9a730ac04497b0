"""File-system rules shared by every writer: nothing already on disk is overwritten."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path


def refuse_overwrite(directory: Path, names: Iterable[str], what: str = "choose an empty output folder") -> None:
    """Raise FileExistsError naming every one of ``names`` that already exists in ``directory``."""
    taken = [name for name in names if (Path(directory) / name).exists()]
    if taken:
        raise FileExistsError(f"{directory} already holds {', '.join(taken)}; {what}")
