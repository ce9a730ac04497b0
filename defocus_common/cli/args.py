"""What the three command-line tools (``capture-agent``, ``depth-server``, ``rig-calib``) share: one help format
that shows every default, ``--version``, one syntax for lists (``22,8``) and sizes (``640x480``), the
server address rule, and errors in the user's words.

Naming: a quantity's flag carries its unit — ``--focus-m``, ``--focal-length-mm``, ``--pixel-pitch-um``,
``--timeout-s`` — and is spelled the same in every tool.
"""

from __future__ import annotations

import argparse
import errno
import json
import os
import sys
import unicodedata
from importlib import metadata
from typing import Any


def version() -> str:
    try:
        return metadata.version("defocus-rig")
    except metadata.PackageNotFoundError:  # a source tree that was never installed
        return "unknown"


SERVER_MODULES = ("torch", "kornia", "diffusers", "matplotlib", "ray", "grpc_health", "grpc_reflection")
"""What the depth server imports beyond the agent's install: the ``server`` extra."""


def missing_server_extra() -> str | None:
    """None where the ``server`` extra is installed; else a one-line hint naming what is missing and the fix."""
    from importlib.util import find_spec

    missing = [name for name in SERVER_MODULES if find_spec(name) is None]
    if not missing:
        return None
    return (f"the depth server needs the 'server' extra, which this install lacks (no module {', '.join(missing)}): "
            "pip install -e '.[server]' in the repository (make install installs every extra)")  # fmt: skip


class HelpFormatter(argparse.HelpFormatter):
    """argparse's help, with ``(default: X)`` after every option that has a default worth showing."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if "%(default)" in text or default in (None, False, argparse.SUPPRESS) or not action.option_strings:
            return text
        if isinstance(default, (tuple, list)):
            shown = ",".join(f"{v:g}" if isinstance(v, float) else str(v) for v in default)
        elif isinstance(default, float):
            shown = f"{default:g}"
        else:
            shown = str(default)
        return f"{text} (default: {shown})" if text else f"(default: {shown})"


def parser(prog: str, description: str) -> argparse.ArgumentParser:
    """A tool's top-level parser: the shared help format and ``--version``."""
    top = argparse.ArgumentParser(prog=prog, description=description, formatter_class=HelpFormatter)
    top.add_argument("--version", action="version", version=f"{prog} {version()}")
    return top


def subcommands(top: argparse.ArgumentParser, dest: str = "command") -> Any:
    """``add_subparsers`` (the chosen one in ``args.<dest>``) whose parsers use the shared help format."""
    commands = top.add_subparsers(dest=dest, required=True, metavar=dest.upper())
    original = commands.add_parser

    def add_parser(name: str, **kwargs: Any) -> argparse.ArgumentParser:
        kwargs.setdefault("formatter_class", HelpFormatter)
        if "help" in kwargs:
            kwargs.setdefault("description", kwargs["help"])
        return original(name, **kwargs)

    commands.add_parser = add_parser
    return commands


def numbers(text: str) -> tuple[float, ...]:
    """``22,8`` → (22.0, 8.0): the one list syntax of every tool."""
    try:
        return tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, e.g. 22,8; got {text!r}") from None


def size(text: str) -> tuple[int, int]:
    """``640x480`` → (640, 480)."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, e.g. 640x480; got {text!r}") from None
    if w < 2 or h < 2:
        raise argparse.ArgumentTypeError(f"width and height must be ≥ 2 pixels, got {text!r}")
    return w, h


def positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text!r}")
    return value


def add_session_arguments(parser: argparse.ArgumentParser) -> None:
    """A browser page's session lifetimes: ``--session-idle-h`` and ``--session-max-h``."""
    parser.add_argument("--session-idle-h", type=positive, default=8.0,
                        help="a browser's login ends after this many hours unused (default %(default)s)")  # fmt: skip
    parser.add_argument("--session-max-h", type=positive, default=24.0,
                        help="and this many hours after it logged in, used or not (default %(default)s)")  # fmt: skip


def host_port(text: str) -> str:
    """A server address ``HOST:PORT`` (``[::1]:50051`` for IPv6, ``unix:PATH`` for a socket); a bare host is
    refused rather than silently taking port 443."""
    if text.startswith("unix:"):
        return text
    host, sep, port = text.rpartition(":")
    if not sep or not host or (":" in host and not host.startswith("[")):
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, e.g. 192.168.1.20:50051; got {text!r}")
    try:
        number = int(port)
    except ValueError:
        number = -1
    if not 1 <= number <= 65535:
        raise argparse.ArgumentTypeError(f"port must be 1–65535, got {port!r} in {text!r}")
    return text


def describe(error: BaseException) -> str:
    """An exception as one line a user can act on: ``c.png: no such file``, not ``[Errno 2] …``."""
    if isinstance(error, OSError) and error.errno is not None and error.strerror:
        name = error.filename
        reason = {
            errno.ENOENT: "no such file or folder",
            errno.EACCES: "permission denied",
            errno.EISDIR: "is a folder, not a file",
            errno.ENOTDIR: "a part of the path is not a folder",
            errno.ENOSPC: "the disk is full",
            errno.EEXIST: "already exists",
        }.get(error.errno, (error.strerror or str(error)).lower())
        return f"{name}: {reason}" if name else reason
    return str(error) or type(error).__name__


def terminal_safe(text: str) -> str:
    """``text`` with every control, format and line-separator character escaped (``\\n``, ``\\x1b``,
    ``\\u202e``): a file name holding a newline or an ANSI escape cannot forge a line or recolour the terminal."""
    return "".join(
        ascii(c)[1:-1] if unicodedata.category(c) in ("Cc", "Cf", "Zl", "Zp") and c != "\t" else c for c in text
    ).replace("\t", "\\t")


def fail(prog: str, command: str, error: BaseException | str, as_json: bool, code: int = 2) -> int:
    """Report a failure: one line on stderr (:func:`terminal_safe`), and with ``--json`` a JSON object on stdout
    as well (JSON escapes on its own)."""
    message = error if isinstance(error, str) else describe(error)
    if as_json:
        print(json.dumps({"error": message, "command": command, "exit_code": code}))
    print(f"{prog} {command}: {terminal_safe(message)}", file=sys.stderr)
    return code


def warn(text: str, label: str = "warning") -> None:
    """One ``warning:`` (or ``label``) line on stderr, :func:`terminal_safe`."""
    print(f"{label}: {terminal_safe(text)}", file=sys.stderr)


def quiet_grpc_core() -> None:
    """gRPC's C core logs to stderr on its own (connection failures); our messages say it better. Takes effect
    when set before grpc is first imported; a GRPC_VERBOSITY the user set wins."""
    os.environ.setdefault("GRPC_VERBOSITY", "NONE")
