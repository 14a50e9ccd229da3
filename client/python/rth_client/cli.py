"""What every rth command-line tool shares: `--help` that shows each default,
and one line (not a traceback) for the mistakes users make: no server at the
address, an output folder that is in use, a missing file. `--debug` shows the
traceback anyway; anything else (a bug) keeps its traceback."""

from __future__ import annotations

import argparse
import functools
import sys

import grpc

START_SERVER = "start one with `cargo run --release -p rth-server` (in another terminal) or pass --server"


class UsageError(Exception):
    """A mistake in how a tool was called, reported as one line."""


class _Formatter(argparse.ArgumentDefaultsHelpFormatter):
    def _get_help_string(self, action):
        text = action.help or ""
        if any(action.default is hidden for hidden in (None, False, argparse.SUPPRESS)) or "%(default)" in text:
            return text
        return f"{text} (default: %(default)s)".lstrip()


def parser(description: str, epilog: str | None = None) -> argparse.ArgumentParser:
    """An argument parser whose help shows every default, with `--debug`."""
    ap = argparse.ArgumentParser(description=description, epilog=epilog, formatter_class=_Formatter)
    ap.add_argument("--debug", action="store_true", help="show the full traceback of any error")
    return ap


def add_server_args(ap: argparse.ArgumentParser) -> None:
    """--server, --token and the TLS files, as every tool that talks to a server takes them."""
    ap.add_argument("--server", default="127.0.0.1:50051", help="gRPC address (host:port)")
    ap.add_argument("--token", help="bearer token, if the server requires one")
    ap.add_argument("--tls-ca", help="PEM file of the CA that signed the server's certificate: connect over TLS")
    ap.add_argument("--tls-cert", help="with --tls-ca: this client's certificate (PEM), for a server started with --tls-client-ca")
    ap.add_argument("--tls-key", help="the private key of --tls-cert (PEM)")


def add_mode_arg(ap: argparse.ArgumentParser) -> None:
    """--mode, as the tools that run steps take it; `resolve_mode` fills in the default."""
    from .client import MODES

    ap.add_argument("--mode", choices=sorted(MODES), help="querying mode (default: the checkpoint's, GetModel's default_mode: async, or sync for one trained with --motion-target current)")


def resolve_mode(args: argparse.Namespace, info) -> str:
    """`args.mode`, or the checkpoint's default mode when none was given (stored back in args)."""
    from .client import default_mode

    args.mode = args.mode or default_mode(info)
    return args.mode


def connect(args: argparse.Namespace, **kwargs):
    """The RthClient that `add_server_args`' flags describe."""
    from .client import RthClient, TlsFiles

    if (args.tls_cert or args.tls_key) and not args.tls_ca:
        raise UsageError("--tls-cert and --tls-key need --tls-ca (the server's CA)")
    tls = TlsFiles(args.tls_ca, args.tls_cert, args.tls_key) if args.tls_ca else None
    return RthClient(args.server, token=args.token, tls=tls, **kwargs)


def one_line(error: BaseException) -> str | None:
    """The message for an ordinary mistake, or None when `error` looks like a bug."""
    if isinstance(error, grpc.RpcError) and hasattr(error, "code"):
        code, details = error.code(), error.details()
        if code == grpc.StatusCode.UNAVAILABLE:
            return f"cannot reach the rth server ({details}); {START_SERVER}"
        if code == grpc.StatusCode.DEADLINE_EXCEEDED:
            return f"the rth server did not answer in time ({details}); is it overloaded, or is --server another service?"
        return f"the server refused: {code.name}: {details}"
    if isinstance(error, (UsageError, FileExistsError, FileNotFoundError, NotADirectoryError, IsADirectoryError, PermissionError)):
        return str(error)
    return None


def friendly_errors(main):
    """Wraps a tool's `main(argv)`: ordinary mistakes print one line to stderr
    and exit 2; Ctrl-C exits 130; with `--debug` every error keeps its traceback."""

    @functools.wraps(main)
    def wrapper(argv=None) -> int:
        args = sys.argv[1:] if argv is None else argv
        try:
            return main(argv)
        except KeyboardInterrupt:
            print("interrupted", file=sys.stderr)
            return 130
        except Exception as e:
            message = one_line(e)
            if message is None or "--debug" in args:
                raise
            print(f"error: {message}", file=sys.stderr)
            return 2

    return wrapper
