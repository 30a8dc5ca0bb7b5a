"""``pytest-pbs serve``: a LeRobot checkpoint or a policy factory behind openpi's websocket
protocol, batching the requests of all clients (see :mod:`pytest_pbs.policies.serve`).

The server has no authentication: it binds 127.0.0.1 unless ``--host`` says otherwise, and says
so on standard error when it does."""

from __future__ import annotations

import argparse
import ipaddress
import logging
import sys

from pytest_pbs.errors import PbsInputError

HELP = "serve a LeRobot checkpoint or MODULE:CALLABLE over openpi's websocket protocol"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the command's arguments."""
    parser.add_argument("policy", help="LeRobot checkpoint folder, or MODULE:CALLABLE")
    parser.add_argument(
        "--host",
        default="127.0.0.1",
        help="address to bind (default 127.0.0.1: this machine only; the server has no "
        "authentication, so another address lets every machine that reaches it run inferences)",
    )
    parser.add_argument("--port", type=int, default=8000, help="port (default 8000; 0 = any)")
    parser.add_argument(
        "--max-batch", type=int, default=8, help="most requests run as one batch (default 8)"
    )
    parser.add_argument(
        "--max-wait-ms",
        type=float,
        default=2.0,
        help="how long a request waits for others to batch with (default 2 ms)",
    )
    parser.add_argument(
        "--chunk-size",
        type=int,
        default=None,
        help="actions per answer (default: the checkpoint's n_action_steps)",
    )
    parser.add_argument(
        "--max-frame-mb",
        type=float,
        default=None,
        help="largest request frame in MiB (default: what --max-batch observations of the "
        "policy need; a larger frame closes that connection)",
    )
    parser.add_argument("--device", default="cpu", help="torch device (default cpu)")
    parser.add_argument("--num-threads", type=int, default=None, help="torch threads")


def _loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def run(args: argparse.Namespace) -> int:
    """Serve until interrupted."""
    from pytest_pbs.policies.serve import OpenpiPolicyServer, load_served_policy
    from pytest_pbs.policies.serve_safety import public_name

    if args.max_frame_mb is not None and not args.max_frame_mb > 0:
        raise PbsInputError(f"--max-frame-mb must be > 0, got {args.max_frame_mb}")
    if args.max_batch < 1:
        raise PbsInputError(f"--max-batch must be >= 1, got {args.max_batch}")
    if args.max_wait_ms < 0:
        raise PbsInputError(f"--max-wait-ms must be >= 0, got {args.max_wait_ms}")
    if args.chunk_size is not None and args.chunk_size < 1:
        raise PbsInputError(f"--chunk-size must be >= 1, got {args.chunk_size}")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    policy = load_served_policy(
        args.policy, device=args.device, chunk_size=args.chunk_size, num_threads=args.num_threads
    )
    try:
        server = OpenpiPolicyServer(
            policy,
            host=args.host,
            port=args.port,
            metadata={"served_by": "pytest-pbs", "policy": public_name(args.policy)},
            max_batch=args.max_batch,
            max_wait_ms=args.max_wait_ms,
            max_frame_bytes=(None if args.max_frame_mb is None else int(args.max_frame_mb * 2**20)),
        )
    except OSError as exc:
        raise PbsInputError(f"cannot listen on {args.host}:{args.port}: {exc}") from None
    if not _loopback(args.host):
        print(
            f"warning: serving on {args.host}, not loopback: the server has no authentication, "
            "so every machine that reaches this port can run inferences (and send frames up "
            f"to {server.max_frame_bytes / 2**20:.1f} MiB); bind 127.0.0.1 and tunnel (ssh -L) "
            "unless the network is yours",
            file=sys.stderr,
            flush=True,
        )
    print(
        f"serving {args.policy} at {server.uri} (max batch {args.max_batch}, "
        f"max wait {args.max_wait_ms:g} ms, frames up to {server.max_frame_bytes / 2**20:.1f} "
        "MiB; GET /healthz for liveness)",
        flush=True,
    )
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.stop()
    return 0
