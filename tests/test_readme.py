"""The README's examples as written: every command line of the three tools in its ``sh`` blocks parses with the
tool's own parser (each flag exists and each value is valid), and the walk-through a newcomer follows on a
fresh clone (init-rig, simulate, import, an offline solve) runs."""

from __future__ import annotations

import contextlib
import io
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from calib.cli import build_parser as calib_parser
from capture_agent.cli import build_parser as agent_parser
from defocus_common.scene import read_scene
from depth_server.cli import build_parser as server_parser

README = Path(__file__).resolve().parents[1] / "README.md"
PARSERS = {"capture-agent": agent_parser, "depth-server": server_parser, "rig-calib": calib_parser}


def commands() -> list[tuple[int, list[str]]]:
    """(line number, argv) of each command line of the tools in the README's ``sh`` blocks, continuations joined."""
    out, inside, pending, start = [], False, "", 0
    for number, line in enumerate(README.read_text().splitlines(), 1):
        if line.startswith("```"):
            inside = line.strip() == "```sh"
            continue
        if not inside:
            continue
        text = (pending + " " + line.strip()) if pending else line.strip()
        start = start if pending else number
        if text.endswith("\\"):
            pending = text[:-1]
            continue
        pending = ""
        argv = shlex.split(text, comments=True)
        if argv and Path(argv[0]).name in PARSERS:
            out.append((start, [Path(argv[0]).name, *argv[1:]]))
    return out


def test_the_readme_shows_every_command():
    seen = {(argv[0], argv[1]) for _, argv in commands()}
    for tool, parser in PARSERS.items():
        sub = next(a for a in parser()._actions if a.__class__.__name__ == "_SubParsersAction")
        assert {(tool, name) for name in sub.choices} <= seen, f"{tool}: a command without an example"


@pytest.mark.parametrize(("line", "argv"), commands(), ids=lambda v: str(v) if isinstance(v, int) else "")
def test_each_example_parses(line, argv):
    stderr = io.StringIO()
    try:
        with contextlib.redirect_stderr(stderr):
            PARSERS[argv[0]]().parse_args(argv[1:])
    except SystemExit as error:
        pytest.fail(f"README.md line {line}: {shlex.join(argv)}: {stderr.getvalue().strip()} (exit {error.code})")


def test_the_walk_through_runs(tmp_path):
    """The README's own lines, in order: a rig file, a simulated scene, its DNGs imported (the simulated scene's
    solve is tests/agent/test_newcomer.py's, from the same line)."""
    text = README.read_text()
    wanted = [
        "capture-agent init-rig -o rig.toml",
        "capture-agent simulate -o scenes/sim",
        "capture-agent import scenes/sim/raw/ -o scenes/desk",
    ]
    bin_dir = Path(sys.executable).parent
    for command in wanted:
        assert re.search(rf"^{re.escape(command)}(\s|$)", text, re.M), command
        argv = shlex.split(command)
        result = subprocess.run([str(bin_dir / argv[0]), *argv[1:]], cwd=tmp_path, capture_output=True, text=True)
        assert result.returncode == 0, (command, result.stderr)
    capture = read_scene(tmp_path / "scenes" / "desk", mmap=True, values=False).info.extra["capture"]
    assert capture["pixel_pitch_source"] == "exif"


PACKAGE_FOLDERS = ("defocus_common", "capture_agent", "depth_server", "calib", "proto")


def layout_rows() -> dict[str, str]:
    """The README's Layout table: each row's folder (its first cell, ``folder/``) → the rest of the row."""
    text = README.read_text()
    section = text[text.index("\n## Layout\n") :]
    section = section[: section.index("\n## ", 1)]
    rows = {}
    for line in section.splitlines():
        cells = line.split(" | ", 1)
        match = re.fullmatch(r"\| `([\w/]+)/`", cells[0])
        if match and len(cells) == 2:
            rows[match.group(1)] = cells[1]
    return rows


def test_the_layout_names_every_module_of_every_package_in_its_folders_row():
    """A module nobody can find on the map is a module a newcomer does not know exists."""
    root = README.parent
    rows = layout_rows()
    missing = []
    for package in PACKAGE_FOLDERS:
        for path in sorted((root / package).rglob("*.py")):
            if path.name == "__init__.py" or path.name.endswith(("_pb2.py", "_pb2_grpc.py")):
                continue
            folder = path.parent.relative_to(root).as_posix()
            if folder.startswith("proto/"):
                folder = "proto"  # the contract's generated package is described on proto's row
            if f"`{path.name}`" not in rows.get(folder, ""):
                missing.append(path.relative_to(root).as_posix())
    assert missing == [], f"README.md's Layout does not name {missing}"
