"""Names that become parts of file-system paths: scene ids and rig names, validated in one place.

A name is 1–64 characters of ``A-Za-z0-9._-`` that starts with a letter, a digit or ``_``: never
``.``, ``..``, a hidden name, a flag-like ``-x``, a separator, NUL or anything outside ASCII. Every
entry point (scene.json, the token file, every request field, the CLIs) goes through these types, and
every path built from one is checked again to stay under its root (:func:`path_under`).
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from defocus_common.errors import InputError

_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9._-]{0,63}")
JOB_ID = re.compile(r"[0-9a-f]{32}")
"""A job id, as the depth server makes them: 32 lowercase hex digits."""
TOKEN_MIN_CHARS = 16
"""A rig's bearer token is one word of at least this many characters (server token files, the agent's)."""
_SHOWN_CHARACTERS = 48


class IdError(InputError):
    """A scene id or rig name broke the rule; the message names the field and shows (a bounded part of) it."""


def shown(value: object, limit: int = _SHOWN_CHARACTERS) -> str:
    """``repr(value)`` cut to about ``limit`` characters, for messages that echo client input."""
    text = repr(value)
    return text if len(text) <= limit else f"{text[:limit]}…' ({len(str(value))} characters)"


def check_name(value: object, field: str) -> str:
    """Return ``value`` if it is a valid name, else raise :class:`IdError` naming ``field``."""
    if not isinstance(value, str) or not _NAME.fullmatch(value):
        raise IdError(
            f"{field} must be 1–64 characters of A-Za-z0-9._- starting with a letter, digit or _, got {shown(value)}"
        )
    return value


class SceneId(str):
    """A validated scene id (``scene.json``'s ``id``; the folder the server keeps the scene in)."""

    __slots__ = ()

    def __new__(cls, value: object, field: str = "scene_id") -> SceneId:
        return super().__new__(cls, check_name(value, field))


class RigName(str):
    """A validated rig name (the token file's first column; the folder of the rig's scenes)."""

    __slots__ = ()

    def __new__(cls, value: object, field: str = "rig") -> RigName:
        return super().__new__(cls, check_name(value, field))


def path_under(root: Path, *names: str) -> Path:
    """``root / names…``, refusing (:class:`IdError`) a path that leaves ``root`` once normalised, or a
    name that is absolute or holds a separator or NUL: a second line of defence behind the name types.
    The check is lexical, so an operator may keep ``root``'s folders on another disk through links."""
    base = os.path.normpath(os.path.abspath(root))
    for name in names:
        if not name or "\0" in name or "/" in name or os.path.isabs(name) or name in (".", ".."):
            raise IdError(f"{shown(name)} is not a plain name")
    path = os.path.normpath(os.path.join(base, *names))
    if os.path.commonpath([base, path]) != base:
        raise IdError(f"{'/'.join(shown(n) for n in names)} leaves its folder")
    return Path(path)
