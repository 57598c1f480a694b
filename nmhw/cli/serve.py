"""``nmhw serve``: host cores of any registered backend for ``remote`` clients.

Prints one line with the URL to give clients (``url=`` of the ``remote`` backend). Without
``--token-file`` a random token is made and printed once. With ``--state-dir`` every core's state
is saved atomically after each operation that changes it and restored at start, so a killed server
restarted on the same directory serves the same weights. Stops on SIGINT or SIGTERM.
"""

from __future__ import annotations

import argparse
import signal

import torch

from nmhw.cli.arguments import INPUT_FILE
from nmhw.cli.numbers import MAX_CORES, SEED, THREADS, count, integer, positive_number
from nmhw.cli.options import add_backend_options, backend_config
from nmhw.constants import DEFAULT_CORES, SEED_LIMIT
from nmhw.errors import ConfigError
from nmhw.registry import BackendSpec, create_core
from nmhw.remote.hosting import HostedCores
from nmhw.remote.keys import new_token, read_token_file
from nmhw.remote.protocol import DEFAULT_MAX_MESSAGE_BYTES
from nmhw.remote.server import DEFAULT_BUSY_POLL_US, CoreServer, is_loopback

MAX_WORKERS = 256
"""The most request-handling threads a server starts (each holds a socket and a stack)."""

DEFAULT_PORT = 5555
MAX_MESSAGE_MIB = float(1 << 20)
"""Largest ``--max-message-mib`` (1 TiB): far above any memory, and within libzmq's int64."""
SIGNAL_CHECK_S = 0.5


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "serve",
        help="host cores for remote clients",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--backend",
        required=True,
        help="registered backend to host (see `nmhw backends`): NAME or NAME:KEY=VALUE,...",
    )
    p.add_argument(
        "--cores",
        type=count(MAX_CORES),
        default=DEFAULT_CORES,
        help="number of cores (default: %(default)s)",
    )
    add_backend_options(p)
    p.add_argument(
        "--seed",
        type=SEED,
        default=None,
        help="core i gets seed SEED + i (default: random)",
    )
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default: loopback only)")
    p.add_argument(
        "--port",
        type=integer(0, 65535),
        default=DEFAULT_PORT,
        help="TCP port; 0 picks a free one",
    )
    p.add_argument(
        "--token-file", type=INPUT_FILE, help="file holding the bearer token clients must send"
    )
    p.add_argument("--state-dir", help="persist core states here and restore them at start")
    p.add_argument(
        "--curve-secret-key-file",
        type=INPUT_FILE,
        metavar="FILE",
        help="encrypt with CURVE using this ZeroMQ secret certificate (the TLS role)",
    )
    p.add_argument("--workers", type=count(MAX_WORKERS), default=4, help="request-handling threads")
    p.add_argument(
        "--busy-poll-us",
        type=float,
        default=DEFAULT_BUSY_POLL_US,
        metavar="US",
        help="keep polling this long after each request before sleeping: saves the "
        "thread wake-up on every round trip of a busy client (0: always sleep; "
        "default: %(default)s)",
    )
    p.add_argument(
        "--threads",
        type=THREADS,
        default=1,
        help="torch threads per operation (default 1: concurrent requests already use the cores)",
    )
    p.add_argument(
        "--max-message-mib",
        type=positive_number(MAX_MESSAGE_MIB),
        default=DEFAULT_MAX_MESSAGE_BYTES / 2**20,
        help="largest message accepted (default: %(default)g MiB)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.seed is not None and args.seed + args.cores > SEED_LIMIT:
        raise ConfigError(
            f"--seed {args.seed} gives core {args.cores - 1} seed {args.seed + args.cores - 1}, "
            f"past the largest, 2**63 - 1: give a seed below {SEED_LIMIT - args.cores + 1}"
        )
    torch.set_num_threads(args.threads)
    backend, options = BackendSpec.parse(args.backend)
    config = backend_config(args, options)
    cores = [
        create_core(backend, seed=None if args.seed is None else args.seed + i, **config)
        for i in range(args.cores)
    ]
    hosted = HostedCores(cores, state_dir=args.state_dir)
    restored = hosted.restore()
    token = read_token_file(args.token_file) if args.token_file else new_token()
    server = CoreServer(
        hosted,
        token=token,
        host=args.host,
        port=args.port,
        workers=args.workers,
        max_message_bytes=int(args.max_message_mib * 2**20),
        curve_secret_key_file=args.curve_secret_key_file,
        busy_poll_us=args.busy_poll_us,
    )
    url = server.start()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: server.stop())
    if restored:
        print(f"nmhw serve: restored core(s) {restored} from {args.state_dir}", flush=True)
    d = cores[0].describe()
    print(
        f"nmhw serve: {args.cores} {args.backend} core(s) of {d.rows}x{d.cols} at {url}", flush=True
    )
    if not args.token_file:
        print(f"nmhw serve: token {token}", flush=True)
    if not is_loopback(args.host) and args.curve_secret_key_file is None:
        print("nmhw serve: warning: listening beyond loopback without CURVE encryption", flush=True)
    # Wake now and then: a SIGTERM that lands on another thread only flags the Python handler,
    # which runs once the main thread does (a wait without timeout could miss it for good).
    while not server.wait(SIGNAL_CHECK_S):
        pass
    return 0
