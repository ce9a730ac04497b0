"""``capture-agent``: the rig's command line."""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from defocus_common.scene import SceneError
from defocus_common.solve_options import add_solve_arguments, solve_request_from_args


def _connection(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--server", required=True, help="depth server HOST:PORT")
    parser.add_argument("--token-file", type=Path, help="file holding this rig's bearer token (or $DEFOCUS_TOKEN)")
    parser.add_argument("--tls-ca", type=Path, help="PEM CA bundle: talk TLS and verify the server")
    parser.add_argument("--tls-cert", type=Path, help="PEM client certificate chain, for mutual TLS")
    parser.add_argument("--tls-key", type=Path, help="PEM client key, for mutual TLS")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="capture-agent", description="Capture aperture brackets and get metric depth."
    )
    commands = parser.add_subparsers(dest="command", required=True)
    upload = commands.add_parser("upload", help="upload a scene directory (resumes a broken upload)")
    upload.add_argument("scene", type=Path, help="scene directory")
    _connection(upload)
    solve = commands.add_parser("solve", help="upload a scene, solve it on the server and fetch the result files")
    solve.add_argument("scene", type=Path, help="scene directory")
    solve.add_argument("-o", "--out", type=Path, required=True, help="output folder (must not hold earlier results)")
    _connection(solve)
    add_solve_arguments(solve, marigold_path=False)
    return parser


def _client(args: argparse.Namespace):
    from capture_agent.client import DepthClient

    token = args.token_file.read_text().strip() if args.token_file else os.environ.get("DEFOCUS_TOKEN")
    client_certificate = None
    if (args.tls_cert is None) != (args.tls_key is None):
        raise ValueError("--tls-cert and --tls-key go together")
    if args.tls_cert is not None:
        client_certificate = (args.tls_key.read_bytes(), args.tls_cert.read_bytes())
    roots = args.tls_ca.read_bytes() if args.tls_ca else None
    return DepthClient(args.server, token=token, root_certificates=roots, client_certificate=client_certificate)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from capture_agent.client import DepthServiceError

    try:
        with _client(args) as client:
            if args.command == "upload":
                scene_id = client.upload(args.scene)
                print(f"uploaded {args.scene} as scene {scene_id} ({client.bytes_sent} bytes sent)")
            else:
                request = solve_request_from_args(args)
                from tqdm import tqdm

                bar = tqdm(total=request.options.iterations, desc="solve", unit="it", disable=not sys.stderr.isatty())

                def progress(event) -> None:
                    if event.HasField("progress"):
                        bar.update(event.progress.iteration - bar.n)
                        bar.set_postfix_str(f"loss={event.progress.loss:.3e}", refresh=False)
                    elif event.status.queue_position:
                        bar.set_description(f"queued #{event.status.queue_position}")

                metadata = client.solve(args.scene, args.out, request, progress)
                bar.close()
                scale = (
                    ""
                    if not metadata.HasField("alpha")
                    else f", alpha {metadata.alpha:.4f} m, beta {metadata.beta:.4f} m"
                )
                print(f"{metadata.iterations_run} iterations, final loss {metadata.final_loss:.3e}{scale}")
                print(f"wrote {args.out}/")
    except (DepthServiceError, SceneError, ValueError, FileExistsError, OSError) as error:
        print(f"capture-agent {args.command}: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
