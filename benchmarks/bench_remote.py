"""The `remote` backend on loopback: overhead against a local core, and a bounded load test.

    python benchmarks/bench_remote.py [--clients 4] [--requests 200] [--batch 100] [--repeats 300]
                                      [--stream 8] [--in-flight 1 2 4 8 16]

Starts ``nmhw serve --backend ideal --cores 2`` in a subprocess (127.0.0.1, ephemeral port),
then

1. *overhead*: one client, ``matvec`` at ``--batch`` on a 256 × 256 core; local ``ideal``, remote,
   remote without the network (both ends' code in this process, no sockets), a bare ZeroMQ
   echo of the same bytes (the transport alone) and the same round trip to a process that
   does nothing but ``x @ W`` (a floor for remote over ZeroMQ), the same two round trips as raw
   bytes over a Unix-domain socket (the floor for any same-host transport), timed in alternating
   blocks (``benchmarks/timing.py``) so machine load hits all alike; medians and their ratios to
   local;
2. *streams*: ``matvec_many`` over ``--stream`` independent batches, local and remote with each
   number of requests in flight (``--in-flight``), per matvec;
3. *load*: ``--clients`` threads, each with its own remote core (core ``k % 2``), each sending
   ``--requests`` matvecs of distinct random inputs, stopping at ``--max-seconds`` at the latest;
   every reply is checked bit for bit against ``x @ W`` computed here, so a lost, failed or
   mixed-up result is counted. Prints throughput and latency percentiles.

Both sides use ``--threads`` torch threads (1: one compute unit per process). The load average
is printed before and after: on a shared machine the ratios move with it.
"""

from __future__ import annotations

import argparse
import os
import platform
import re
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import torch
from timing import BLOCK, block_medians
from transport_floors import Echo, InProcessSocket, UnixFloor

import nmhw
from nmhw.remote import CoreServer, HostedCores
from nmhw.remote.keys import new_token
from nmhw.remote.server import DEFAULT_BUSY_POLL_US

URL_LINE = re.compile(r"at (tcp://127\.0\.0\.1:\d+)")


def start_server(
    token_file: Path,
    threads: int,
    cores: int,
    busy_poll_us: float,
    max_open_files: int | None = None,
) -> tuple[subprocess.Popen, str]:
    limit = (
        ""
        if max_open_files is None
        # as `ulimit -n` would
        else (
            "import resource; "
            f"resource.setrlimit(resource.RLIMIT_NOFILE, ({max_open_files},) * 2); "
        )
    )
    cmd = [
        sys.executable,
        "-c",
        f"{limit}import sys; from nmhw.cli import main; sys.exit(main())",
        "serve",
        "--backend",
        "ideal",
        "--cores",
        str(cores),
        "--port",
        "0",
        "--token-file",
        str(token_file),
        "--busy-poll-us",
        str(busy_poll_us),
    ]
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, env=env)
    for line in proc.stdout:  # the server prints its URL once it listens
        if m := URL_LINE.search(line):
            return proc, m.group(1)
    raise SystemExit("nmhw serve exited before listening")


def overhead(url: str, token_file: Path, batch: int, repeats: int, seed: int) -> None:
    g = torch.Generator().manual_seed(seed)
    w = torch.rand(256, 256, generator=g) * 2 - 1
    x = torch.rand(batch, 256, generator=g) * 2 - 1
    local = nmhw.create_core("ideal")
    remote = nmhw.create_core("remote", url=url, token_file=token_file, core=0)
    token = token_file.read_text()
    in_process = CoreServer(HostedCores([nmhw.create_core("ideal") for _ in range(2)]), token=token)
    no_network = nmhw.create_core("remote", url=url, token_file=token_file, core=1)
    no_network.connection._socket = InProcessSocket(in_process)
    echo, bare = Echo(), Echo(matvec=True)
    unix_echo, unix_bare = UnixFloor(token_file.parent), UnixFloor(token_file.parent, matvec=True)
    cores = {"local": local, "remote": remote, "remote, no network": no_network}
    for core in cores.values():
        core.program(w)
    for name, core in cores.items():
        assert torch.equal(core.matvec(x), local.matvec(x)), f"{name} and local results differ"
    calls = {
        "local": local.matvec,
        "remote": remote.matvec,
        "ZeroMQ echo, same bytes": echo.matvec,
        "ZeroMQ + bare x @ W": bare.matvec,
        "remote, no network": no_network.matvec,
        "Unix socket echo": unix_echo.matvec,
        "Unix socket + bare x @ W": unix_bare.matvec,
    }
    med = dict(
        zip(calls, block_medians([lambda f=f: f(x) for f in calls.values()], repeats), strict=True)
    )
    print(
        f"overhead at batch {batch}, medians of {repeats} calls each, "
        f"in alternating blocks of {BLOCK}:"
    )
    for name in calls:
        print(f"  {name:24s} {med[name] * 1e6:8.1f} us   {med[name] / med['local']:6.2f} x local")
    print("  (goal: remote <= 3 x local)")
    for peer in (remote, echo, bare, unix_echo, unix_bare):
        peer.close()


def streamed(
    url: str, token_file: Path, batch: int, stream: int, depths: list[int], repeats: int, seed: int
) -> None:
    """``matvec_many`` over ``stream`` batches: local, and remote with each number of requests
    in flight."""
    g = torch.Generator().manual_seed(seed + 2)
    w = torch.rand(256, 256, generator=g) * 2 - 1
    xs = [torch.rand(batch, 256, generator=g) * 2 - 1 for _ in range(stream)]
    local = nmhw.create_core("ideal")
    cores = {"local": local}
    for depth in depths:
        cores[f"remote, {depth} in flight"] = nmhw.create_core(
            "remote", url=url, token_file=token_file, core=0, requests_in_flight=depth
        )
    for core in cores.values():
        core.program(w)
    want = local.matvec_many(xs)
    for name, core in cores.items():
        assert all(torch.equal(a, b) for a, b in zip(core.matvec_many(xs), want, strict=True)), (
            f"{name} and local differ"
        )
    med = dict(
        zip(
            cores,
            block_medians([lambda c=c: c.matvec_many(xs) for c in cores.values()], repeats),
            strict=True,
        )
    )
    print(
        f"matvec_many of {stream} batches of {batch}, per matvec, medians of {repeats} calls each:"
    )
    for name in cores:
        print(
            f"  {name:24s} {med[name] / stream * 1e6:8.1f} us   "
            f"{med[name] / med['local']:6.2f} x local"
        )
    for name, core in cores.items():
        if name != "local":
            core.close()


def load(
    url: str,
    token_file: Path,
    clients: int,
    requests: int,
    batch: int,
    max_seconds: float,
    cores: int,
    seed: int,
) -> None:
    g = torch.Generator().manual_seed(seed + 1)
    weights = [torch.rand(256, 256, generator=g) * 2 - 1 for _ in range(cores)]
    for i, w in enumerate(weights):
        core = nmhw.create_core("remote", url=url, token_file=token_file, core=i)
        core.program(w)
        core.close()
    latencies: list[list[float]] = [[] for _ in range(clients)]
    errors: list[str] = []
    mismatches = [0] * clients
    deadline = time.monotonic() + max_seconds
    barrier = threading.Barrier(clients + 1)

    def client(k: int) -> None:
        core = nmhw.create_core(
            "remote", url=url, token_file=token_file, core=k % cores, timeout_s=30.0
        )
        rng = torch.Generator().manual_seed(seed * 1000 + k)
        w = weights[k % cores]
        barrier.wait()
        try:
            for _ in range(requests):
                if time.monotonic() > deadline:
                    break
                x = torch.rand(batch, 256, generator=rng) * 2 - 1
                t = time.perf_counter()
                y = core.matvec(x)
                latencies[k].append(time.perf_counter() - t)
                mismatches[k] += not torch.equal(y, x @ w)
        except Exception as exc:  # noqa: BLE001 - counted and printed: the load test must show none
            errors.append(f"client {k}: {exc!r}")
        finally:
            core.close()

    threads = [threading.Thread(target=client, args=(k,)) for k in range(clients)]
    for t in threads:
        t.start()
    barrier.wait()
    start = time.perf_counter()
    for t in threads:
        t.join()
    wall = time.perf_counter() - start
    done = sum(len(v) for v in latencies)
    lat = np.array([x for v in latencies for x in v]) * 1e3
    print(
        f"load: {clients} clients x {requests} matvecs at batch {batch} on {cores} cores "
        f"(stop after {max_seconds:g} s)"
    )
    print(
        f"  completed {done}/{clients * requests}, errors {len(errors)}, "
        f"wrong results {sum(mismatches)}"
    )
    for e in errors[:5]:
        print(f"  {e}")
    if done:
        print(
            f"  wall {wall:.2f} s: {done / wall:.0f} requests/s, "
            f"{done * batch / wall:.0f} vectors/s"
        )
        p50, p95, p99 = np.percentile(lat, [50, 95, 99])
        print(f"  latency ms: p50 {p50:.2f}  p95 {p95:.2f}  p99 {p99:.2f}  max {lat.max():.2f}")


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--clients", type=int, default=4)
    p.add_argument("--requests", type=int, default=200, help="matvecs per client")
    p.add_argument("--batch", type=int, default=100)
    p.add_argument(
        "--repeats", type=int, default=300, help="timed matvecs per side for the overhead"
    )
    p.add_argument("--stream", type=int, default=8, help="batches per matvec_many call")
    p.add_argument(
        "--in-flight",
        type=int,
        nargs="+",
        default=[1, 2, 4, 8, 16],
        help="remote requests_in_flight values to time matvec_many with",
    )
    p.add_argument("--cores", type=int, default=2)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--max-seconds", type=float, default=120.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--busy-poll-us",
        type=float,
        default=DEFAULT_BUSY_POLL_US,
        help="the server's busy poll after each request (nmhw serve --busy-poll-us)",
    )
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    print(
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
        f"torch {torch.__version__}, "
        f"load average {os.getloadavg()[0]:.2f}, seed {args.seed}, threads {args.threads}, "
        f"server busy poll {args.busy_poll_us:g} µs"
    )
    with tempfile.TemporaryDirectory() as tmp:
        token_file = Path(tmp) / "token"
        token_file.write_text(new_token())
        proc, url = start_server(token_file, args.threads, args.cores, args.busy_poll_us)
        try:
            overhead(url, token_file, args.batch, args.repeats, args.seed)
            streamed(
                url,
                token_file,
                args.batch,
                args.stream,
                args.in_flight,
                args.repeats // 4,
                args.seed,
            )
            load(
                url,
                token_file,
                args.clients,
                args.requests,
                args.batch,
                args.max_seconds,
                args.cores,
                args.seed,
            )
            print(f"load average at the end {os.getloadavg()[0]:.2f}")
        finally:
            proc.terminate()
            proc.wait(timeout=30)


if __name__ == "__main__":
    main()
