"""Text documents handed over by a user or a peer — scene.json, rig.json, BOARD.json, rig.toml — read and
decoded in one place, so every damaged one is refused the same way: one line naming the file, whether it is
missing, larger than any real one, not UTF-8, not JSON or TOML, or nested deeper than the parser's stack.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from defocus_common.errors import InputError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

MAX_DOCUMENT_BYTES = 4 * 2**20
"""No document the project writes comes near this (a scene.json is a few kB); a larger one is not one of them."""


def read_text(path: Path, where: str, error: type[InputError] = InputError) -> str:
    """The UTF-8 text of ``path``; ``where`` names it in messages (``"calibration file rig.json"``)."""
    try:
        with open(path, "rb") as handle:
            data = handle.read(MAX_DOCUMENT_BYTES + 1)
    except FileNotFoundError:
        raise error(f"{where} does not exist") from None
    except IsADirectoryError:
        raise error(f"{where} is a folder, not a file") from None
    if len(data) > MAX_DOCUMENT_BYTES:
        raise error(f"{where} is larger than {MAX_DOCUMENT_BYTES // 2**20} MiB: not a file this tool wrote")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as decode_error:
        raise error(f"{where} is not UTF-8 text (byte {decode_error.start})") from None


def _parse(loads: Callable[[str], Any], syntax: type[Exception], kind: str, text: str, where: str,
           error: type[InputError]) -> Any:  # fmt: skip
    try:
        return loads(text)
    except syntax as decode_error:
        raise error(f"{where} is not valid {kind}: {decode_error}") from None
    except RecursionError:
        raise error(f"{where} is not valid {kind}: it nests too deeply") from None


def parse_json(text: str, where: str, error: type[InputError] = InputError) -> Any:
    """The JSON document ``text``; a syntax error or nesting too deep for the parser is one ``error``."""
    return _parse(json.loads, json.JSONDecodeError, "JSON", text, where, error)


def parse_toml(text: str, where: str, error: type[InputError] = InputError) -> dict[str, Any]:
    """The TOML document ``text``; a syntax error or nesting too deep for the parser is one ``error``."""
    return _parse(tomllib.loads, tomllib.TOMLDecodeError, "TOML", text, where, error)


def read_json(path: Path, where: str, error: type[InputError] = InputError) -> Any:
    """:func:`read_text` then :func:`parse_json`."""
    return parse_json(read_text(path, where, error), where, error)
