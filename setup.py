"""Builds the gRPC code from proto/ as part of every install (regular and editable)."""

import subprocess
import sys
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py


class BuildWithProto(build_py):
    def run(self) -> None:
        subprocess.check_call([sys.executable, str(Path(__file__).parent / "proto" / "generate.py")])
        super().run()


setup(cmdclass={"build_py": BuildWithProto})
