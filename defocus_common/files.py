"""File-system rules shared by every writer: nothing already on disk is overwritten."""

from __future__ import annotations

import contextlib
import fcntl
import os
import tempfile
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import BinaryIO

from defocus_common.errors import InputError

RAW_SUFFIXES = frozenset(
    ".dng .cr2 .cr3 .crw .nef .nrw .arw .srf .sr2 .rw2 .raf .orf .pef .srw .gpr .3fr .iiq .erf .mef .mos .kdc .dcr "
    ".x3f .rwl .raw".split()
)
"""Camera RAW files by suffix (lower case), as folders of them are searched: imports and calibration views."""


def refuse_overwrite(directory: Path, names: Iterable[str], what: str = "choose an empty output folder") -> None:
    """Raise FileExistsError naming every one of ``names`` that already exists in ``directory``."""
    taken = [name for name in names if (Path(directory) / name).exists()]
    if taken:
        raise FileExistsError(f"{directory} already holds {', '.join(taken)}; {what}")


def fsync_dir(path: Path) -> None:
    """Make a directory's entries (a rename, a new file) durable."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextlib.contextmanager
def folder_lock(folder: Path) -> Iterator[None]:
    """Hold an exclusive lock (flock) on ``folder`` itself: the writers of one folder's entries take turns."""
    fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # releases the lock


def publish_dir(staging: Path, target: Path) -> None:
    """Move the complete folder ``staging`` to ``target`` by one rename, durably, under :func:`folder_lock` of
    ``target``'s folder; never over anything already there (a folder, a file, a symlink, dangling or not):
    of writers racing for one name, exactly one publishes and the others get FileExistsError."""
    with folder_lock(target.parent):
        if os.path.lexists(target):
            kind = "a symlink" if os.path.islink(target) else "it"
            raise FileExistsError(f"{target}: already exists ({kind} appeared while this ran); nothing is overwritten")
        os.rename(staging, target)
        fsync_dir(target.parent)
    if staging.parent != target.parent:
        fsync_dir(staging.parent)


def umask() -> int:
    """This process's umask, read without changing it (``/proc/self/status``), so that no other thread ever creates
    a file under a briefly different one."""
    for line in Path("/proc/self/status").read_text(encoding="ascii").splitlines():
        if line.startswith("Umask:"):
            return int(line.split()[1], 8)
    raise OSError("/proc/self/status: no Umask line")


def private_files() -> None:
    """From now on every file and folder this process creates is its user's alone (0600, 0700), whatever the
    umask it started with: the spool, the server's data folder, the results and their logs hold the rig's
    captures and tokens' listings."""
    os.umask(0o077)


def make_folder_private(folder: Path) -> bool:
    """Close ``folder`` (a spool's or a data folder's root, perhaps made by an older version) to other users, so
    that nothing below it is reachable whatever its own modes; True when it was open."""
    mode = folder.stat().st_mode & 0o777
    if mode & 0o077:
        os.chmod(folder, mode & 0o700)
        return True
    return False


def refuse_open_to_others(path: Path, what: str) -> None:
    """Refuse (as ssh refuses a key) a secret file that users other than its owner may read or write."""
    mode = os.stat(path).st_mode & 0o777
    if mode & 0o077:
        raise InputError(f"{path}: {what} is open to other users (mode {mode:04o}); run 'chmod 600 {path}'")


def write_atomic(path: Path, content: bytes | Callable[[BinaryIO], object]) -> None:
    """Replace ``path`` with ``content`` (bytes, or a function writing to a binary handle) all at once:
    a temporary file in the same folder, fsync, rename, fsync of the folder. Readers see the old file
    or the new one, never a part."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, 0o666 & ~umask())  # what open() would give a new file (mkstemp's are private, 0600)
        with os.fdopen(fd, "wb") as handle:
            if isinstance(content, bytes):
                handle.write(content)
            else:
                content(handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)


def output_folder(path: Path) -> Path:
    """An output folder as the user named it (``-o``): refused when it names a file."""
    if path.exists() and not path.is_dir():
        raise InputError(f"{path}: is a file; -o names an output folder")
    return path
