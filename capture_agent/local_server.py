"""A depth server in a child process on a loopback port: for the demo and for tests.

The server is its own program (``python -m depth_server.cli serve``), as in the field; this process
only starts it, reads the port it announces, and stops it.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

from defocus_common.cli.args import missing_server_extra

_ANNOUNCE = re.compile(r"listening on 127\.0\.0\.1:(\d+)")


class LocalServerError(RuntimeError):
    """The local depth-server did not start; the message names its log."""


class LocalServer:
    """``depth-server serve --listen 127.0.0.1:PORT --data-dir DATA_DIR ARGS…``; its log goes to DATA_DIR.log.

    ``port=0`` lets the server pick a free port; :attr:`target` is the address once started.
    """

    def __init__(self, data_dir: Path, *args: str, port: int = 0) -> None:
        self.data_dir, self.args, self.requested_port = Path(data_dir), args, port
        self.proc: subprocess.Popen | None = None
        self.port = 0
        self.log_path = self.data_dir.parent / f"{self.data_dir.name}.log"

    @property
    def target(self) -> str:
        return f"127.0.0.1:{self.port}"

    def start(self, timeout_s: float = 120.0) -> LocalServer:
        missing = missing_server_extra()
        if missing is not None:
            raise LocalServerError(missing)
        self.data_dir.parent.mkdir(parents=True, exist_ok=True)
        with open(self.log_path, "ab") as log:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "depth_server.cli", "serve", "--listen", f"127.0.0.1:{self.requested_port}",
                 "--data-dir", str(self.data_dir), *self.args],
                stdout=subprocess.PIPE, stderr=log, env=dict(os.environ, PYTHONUNBUFFERED="1"),
            )  # fmt: skip
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            line = self.proc.stdout.readline().decode()
            match = _ANNOUNCE.search(line)
            if match:
                self.port = int(match.group(1))
                return self
            if self.proc.poll() is not None:
                raise LocalServerError(f"depth-server exited with {self.proc.returncode}; see {self.log_path}")
        self.kill(signal.SIGKILL)
        raise TimeoutError(f"depth-server did not start within {timeout_s:.0f} s; see {self.log_path}")

    def kill(self, sig: int = signal.SIGTERM, timeout_s: float = 60.0) -> int:
        """Send ``sig`` (default SIGTERM: a graceful stop) and wait for the exit code."""
        assert self.proc is not None
        self.proc.send_signal(sig)
        code = self.proc.wait(timeout_s)
        self.proc.stdout.close()
        return code

    def __enter__(self) -> LocalServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.kill(signal.SIGKILL)
