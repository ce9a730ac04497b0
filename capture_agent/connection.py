"""Which depth server a command talks to, with which token and TLS files, and what a refusal means in words.

The server comes from the flags, then rig.toml's ``[server]`` table; the token from ``--token-file``, else
``$DEFOCUS_TOKEN``. :func:`connect` opens a :class:`~capture_agent.client.DepthClient` and turns the calls it
refuses into :class:`ServerRefused`, whose message says which server, which token and what to do.
"""

from __future__ import annotations

import contextlib
import os
import socket
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

from capture_agent.client import DepthClient, DepthServiceError, RetryPolicy, TlsMismatch
from capture_agent.rig import Rig, read_rig
from defocus_common.cli.args import host_port, quiet_grpc_core
from defocus_common.errors import InputError
from defocus_common.files import refuse_open_to_others
from defocus_common.ids import TOKEN_MIN_CHARS


class ServerRefused(Exception):
    """A call the depth server refused (or could not be reached for), in the user's words."""


@dataclass(frozen=True)
class ConnectionOptions:
    """The depth-server flags of a command: ``server`` ``HOST:PORT`` (None: the rig's); ``rig_file`` a rig.toml
    giving what the flags leave out; PEM files for TLS; ``timeout_s`` each call's deadline; ``keepalive_s`` how
    long a silent server is waited for (twice), seconds; ``retry`` how often an unanswered call is tried."""

    server: str | None = None
    token_file: Path | None = None
    rig_file: Path | None = None
    tls_ca: Path | None = None
    tls_cert: Path | None = None
    tls_key: Path | None = None
    timeout_s: float = 60.0
    keepalive_s: float = 10.0
    retry: RetryPolicy = RetryPolicy()


@dataclass(frozen=True)
class ServerAddress:
    """Where a command talks to, and with which token (its source is named in messages)."""

    target: str
    token_file: Path | None
    token: str | None


def server_address(options: ConnectionOptions, rig: Rig | None = None) -> ServerAddress:
    """The server from the flags, then rig.toml's [server] table (``rig``, or ``options.rig_file``)."""
    target, token_file = options.server, options.token_file
    if rig is None and (target is None or token_file is None) and options.rig_file is not None:
        rig = read_rig(options.rig_file)
    if rig is not None:
        target, token_file = target or rig.server_target, token_file or rig.token_file
    if target is None:
        raise InputError("no depth server: pass --server HOST:PORT, or --rig with a [server] target")
    return ServerAddress(host_port(target), token_file, read_token(token_file))


def read_token(token_file: Path | None) -> str | None:
    """The bearer token in ``token_file`` (one word, ≥ :data:`TOKEN_MIN_CHARS`), else ``$DEFOCUS_TOKEN``."""
    if token_file is None:
        return os.environ.get("DEFOCUS_TOKEN") or None
    try:
        refuse_open_to_others(token_file, "the rig's token file (--token-file, rig.toml's [server] token_file)")
        token = token_file.read_text(encoding="utf-8").strip()
    except FileNotFoundError:
        raise FileNotFoundError(f"{token_file}: no such file (--token-file)") from None
    except UnicodeDecodeError:
        raise InputError(f"{token_file}: not a text file (--token-file holds the rig's token)") from None
    if len(token) < TOKEN_MIN_CHARS or any(c.isspace() for c in token):
        raise InputError(
            f"{token_file}: a token is one word of at least {TOKEN_MIN_CHARS} characters; this one has {len(token)}"
        )
    return token


def check_resolvable(target: str) -> None:
    """Refuse a host name that does not resolve, before gRPC retries it for a minute."""
    if target.startswith("unix:"):
        return
    host, _, port = target.rpartition(":")
    try:
        socket.getaddrinfo(host.strip("[]"), int(port), type=socket.SOCK_STREAM)
    except socket.gaierror:
        raise InputError(f"--server {target}: cannot resolve host {host!r} (a typo, or no network?)") from None


@contextlib.contextmanager
def connect(options: ConnectionOptions, say: Callable[[str], None], rig: Rig | None = None) -> Iterator[DepthClient]:
    """A :class:`DepthClient` for the command's server; ``say`` tells a person that it is being retried. A refused
    call leaves as :class:`ServerRefused`."""
    quiet_grpc_core()
    server = server_address(options, rig)
    check_resolvable(server.target)
    if (options.tls_cert is None) != (options.tls_key is None):
        raise InputError("--tls-cert and --tls-key go together")
    client_certificate = None
    if options.tls_cert is not None:
        client_certificate = (options.tls_key.read_bytes(), options.tls_cert.read_bytes())
    roots = options.tls_ca.read_bytes() if options.tls_ca else None

    def tell(code, attempt: int, delay_s: float) -> None:
        if attempt == 1:
            say(f"depth server at {server.target} not answering ({code.name}); retrying for a while …")

    client = DepthClient(
        server.target, token=server.token, root_certificates=roots, client_certificate=client_certificate,
        timeout_s=options.timeout_s, keepalive_s=options.keepalive_s, retry=options.retry, on_retry=tell,
    )  # fmt: skip
    try:
        with client:
            yield client
    except DepthServiceError as error:
        raise ServerRefused(refusal_words(server, error)) from None


def refusal_words(server: ServerAddress, error: DepthServiceError) -> str:
    """A refused or failed call in the user's words."""
    if isinstance(error, TlsMismatch):
        return {
            "untrusted": f"TLS: the certificate of the depth server at {server.target} is not trusted by --tls-ca "
            f"(not signed by that CA, or for another host name): pass the CA that signed it ({error})",
            "server-plaintext": f"the depth server at {server.target} does not speak TLS: leave out --tls-ca, or "
            "start it with --tls-cert and --tls-key",
            "server-tls": f"the depth server at {server.target} speaks TLS: pass --tls-ca CA.pem (the CA that signed "
            "its certificate)",
            "client-certificate": f"the depth server at {server.target} asks for a client certificate (mutual TLS): "
            "pass --tls-cert and --tls-key",
        }[error.problem]
    code = error.code.name
    if code == "UNAVAILABLE":
        return (f"cannot reach the depth server at {server.target}: is 'depth-server serve' running there, and is "
                f"--server right? ({error})")  # fmt: skip
    if code == "UNAUTHENTICATED":
        if server.token is None:
            return (f"the depth server at {server.target} wants a token and none was sent: pass --token-file FILE "
                    "(or set DEFOCUS_TOKEN, or [server] token_file in rig.toml)")  # fmt: skip
        source = server.token_file or "$DEFOCUS_TOKEN"
        return f"the depth server at {server.target} refused the token from {source}: it is not in its --token-file"
    return str(error)
