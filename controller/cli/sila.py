"""`powderbot sila`: a SiLA 2 server over a running daemon (the PowderDosing feature).

sila2 is imported inside the run function, so `powderbot --help` does not pay for gRPC.
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import sys
import threading
from pathlib import Path

from powderbot.controller.cli.arg_types import daemon_url, port_number, token_args
from powderbot.controller.cli.common import materials_parent, seed_parent, use
from powderbot.controller.cli.exit_codes import EXIT_OK
from powderbot.controller.service.client import DEFAULT_URL, Client, DaemonUnavailable
from powderbot.drivers.errors import ConfigError

DEFAULT_PORT = 50052


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = subparsers.add_parser(
        "sila",
        help="serve the daemon as a SiLA 2 server (PowderDosing feature)",
        description="A SiLA 2 server forwarding to a running `powderbot daemon`: DispensePowder (observable), "
        "Abort, Hold, Resume, and the CellState and Materials properties. Encrypted with a self-signed "
        "certificate unless --cert/--key are given; announced by SiLA Server Discovery (zeroconf) unless "
        "--no-discovery. See docs/integrations.md.",
    )
    p.add_argument(
        "--url",
        type=daemon_url,
        default=os.environ.get("POWDERBOT_URL") or DEFAULT_URL,
        help=f"daemon URL (default $POWDERBOT_URL or {DEFAULT_URL})",
    )
    token_args(p, default=os.environ.get("POWDERBOT_TOKEN") or None, fallback="$POWDERBOT_TOKEN")
    p.add_argument("--host", default="127.0.0.1", help="address the SiLA server binds (default 127.0.0.1)")
    p.add_argument("--port", type=port_number, default=DEFAULT_PORT, help=f"SiLA server port (default {DEFAULT_PORT})")
    use(p, materials_parent(help="the daemon's --materials file, if it has one"))
    p.add_argument("--name", default="powderbot", help="SiLA server name")
    p.add_argument("--uuid", type=_uuid, default=None, help="SiLA server UUID (default: a new one each start)")
    use(p, seed_parent(None, help='simulated lab seed for every job (reproducible runs)'))
    p.add_argument("--cert", type=Path, default=None, help="PEM certificate chain (with --key)")
    p.add_argument("--key", type=Path, default=None, help="PEM private key (with --cert)")
    p.add_argument(
        "--ca-file", type=Path, default=None, help="write the self-signed certificate here (clients trust it as CA)"
    )
    p.add_argument("--insecure", action="store_true", help="no TLS (violates SiLA 2; loopback testing only)")
    p.add_argument("--no-discovery", action="store_true", help="do not announce the server over zeroconf")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from powderbot.controller.service.integrations.sila_server import build_server
    from powderbot.drivers.lab.materials import library_with

    if (args.cert is None) != (args.key is None):
        raise ConfigError("--cert and --key go together")
    if args.insecure and (args.cert or args.ca_file):
        raise ConfigError("--insecure takes no --cert, --key or --ca-file")
    client = Client(args.url, args.token)
    try:
        client.call("GET", "/state")
    except DaemonUnavailable as exc:  # not fatal: the daemon may start later; each call says so
        print(f"powderbot sila: warning: {exc}", file=sys.stderr)
    server = build_server(client, library_with(args.materials).names(), name=args.name, uuid=args.uuid, seed=args.seed)
    discovery = not args.no_discovery
    # sila2 passes the port on to gRPC and to the discovery announcement but never says which port
    # gRPC bound, so --port 0 is resolved here: the readiness line and discovery give the real one.
    port = args.port or _free_port(args.host)
    if args.insecure:
        server.start_insecure(args.host, port, enable_discovery=discovery)
    else:
        if args.cert is not None:
            key, cert = args.key.read_bytes(), args.cert.read_bytes()
        else:  # self-signed, as sila2 would make it; made here so it also works without discovery
            from sila2.server.encryption import generate_self_signed_certificate

            key, cert = generate_self_signed_certificate(server.server_uuid, args.host)
            if args.ca_file is not None:
                args.ca_file.write_bytes(cert)
        # Discovery carries the CA of a self-signed certificate, so a discovering client trusts it.
        ca = None if args.cert is not None or not discovery else cert
        server.start(args.host, port, private_key=key, cert_chain=cert, ca_for_discovery=ca, enable_discovery=discovery)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    print(f"powderbot sila listening on {args.host}:{port} (daemon {args.url})", flush=True)
    try:
        stop.wait()
    finally:
        server.stop(grace_period=2.0)
    return EXIT_OK


def _free_port(host: str) -> int:
    """A port free on `host` now (the OS's pick), for --port 0."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    try:
        with socket.socket(family, socket.SOCK_STREAM) as sock:
            sock.bind((host, 0))
            return int(sock.getsockname()[1])
    except OSError as exc:
        raise ConfigError(f"cannot listen on {host}: {exc.strerror or exc}") from None


def _uuid(text: str) -> str:
    """An argparse type: a UUID, as SiLA requires of a server's identity."""
    import uuid

    try:
        return str(uuid.UUID(text))
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a UUID: {text!r}") from None
