"""The server's memory under hostile peers (``nmhw.remote.hostile``), on loopback, bounded.

    python benchmarks/bench_hostile_peers.py [--flood-mib 600] [--replies 30] [--reply-mib 16]
                                             [--idle 110] [--max-open-files 128] [--max-seconds 30]
                                             [--knock-seconds 10]

Each probe gets a fresh ``nmhw serve --backend ideal --cores 1`` (127.0.0.1, ephemeral port):

1. *flood, NULL* / *flood, PLAIN wrong token*: a peer without the token sends a handshake and
   then ``--flood-mib`` MiB of frames with MORE set, never a last one, reconnecting whenever the
   server closes the connection;
2. *unread replies*: a peer with the token sends ``--replies`` matvecs whose replies are
   ``--reply-mib`` MiB each and never reads one;
3. *idle, NULL* / *idle, silent*: the server runs under ``ulimit -n --max-open-files``;
   ``--idle`` connections finish a NULL handshake (or send nothing) and sit idle.

For each it prints the bytes the probe got the kernel to accept, the server's resident memory
(RSS, ``/proc``) before, at its peak (sampled every 20 ms) and after, and how long a legitimate
client then took to connect, program and read back a block (while the idle connections are
still open). Every probe stops at ``--max-seconds``.

4. *knocking*: for ``--knock-seconds`` a peer opens connections with a wrong token, each as soon
   as the last was refused, once against the default busy poll (2 ms) and once with
   ``--busy-poll-us 0``: the refusals a second, the server's CPU time (``/proc``) as a share of
   one core, and per refusal.
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import threading
import time
from pathlib import Path

import torch
from bench_remote import start_server

import nmhw
from nmhw.remote.hostile import (
    cpu_seconds,
    flood_unfinished_message,
    idle_connections,
    null_handshake,
    plain_handshake,
    rss_bytes,
    unread_replies,
    wrong_token_handshakes,
)
from nmhw.remote.keys import new_token

MB = 1e6


class PeakRss:
    """The highest RSS of a process, sampled in a thread."""

    def __init__(self, pid: int) -> None:
        self.pid, self.peak, self._stop = pid, rss_bytes(pid), threading.Event()
        self._thread = threading.Thread(target=self._sample, daemon=True)
        self._thread.start()

    def _sample(self) -> None:
        while not self._stop.wait(0.02):
            self.peak = max(self.peak, rss_bytes(self.pid))

    def stop(self) -> int:
        self._stop.set()
        self._thread.join()
        return self.peak


def serve_client(url: str, token: str) -> float:
    """Seconds a fresh client takes to connect, program a block and read it back."""
    start = time.monotonic()
    core = nmhw.create_core("remote", url=url, token=token, core=0, timeout_s=5.0, retries=5)
    w = torch.rand(16, 16)
    core.program(w)
    assert torch.equal(core.read(rows=(0, 16), cols=(0, 16)), w)
    core.close()
    return time.monotonic() - start


def knocking(token_file: Path, busy_poll_us: float, seconds: float) -> None:
    """Print how often a wrong-token peer gets refused and what it costs the server's CPU."""
    proc, url = start_server(token_file, 1, 1, busy_poll_us)
    try:
        time.sleep(1.0)
        cpu, start = cpu_seconds(proc.pid), time.monotonic()
        knocks = wrong_token_handshakes(url, seconds)
        elapsed = time.monotonic() - start
        share = (cpu_seconds(proc.pid) - cpu) / elapsed
        print(
            f"knocking, wrong token, busy poll {busy_poll_us:g} us: {knocks / elapsed:.0f} "
            f"refused/s, server CPU {100 * share:.0f} % of a core, "
            f"{1e6 * share * elapsed / max(knocks, 1):.0f} us a refusal",
            flush=True,
        )
    finally:
        proc.kill()
        proc.wait()


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--flood-mib", type=int, default=600)
    ap.add_argument("--replies", type=int, default=30)
    ap.add_argument("--reply-mib", type=int, default=16)
    ap.add_argument("--idle", type=int, default=110)
    ap.add_argument("--max-open-files", type=int, default=128)
    ap.add_argument("--max-seconds", type=float, default=30.0)
    ap.add_argument("--knock-seconds", type=float, default=10.0)
    args = ap.parse_args()
    token = new_token()
    batch = (args.reply_mib << 20) // (256 * 4)

    def flood(handshake: bytes):
        return lambda url, port, pid: (
            flood_unfinished_message(
                "127.0.0.1", port, handshake, args.flood_mib << 20, args.max_seconds
            ),
            None,
        )

    def hog(url, port, pid):
        sock = unread_replies(url, token, args.replies, batch)
        probe = nmhw.create_core("remote", url=url, token=token, core=0, timeout_s=30.0)
        deadline = time.monotonic() + args.max_seconds
        while probe.stats["mvms"] < args.replies * batch and time.monotonic() < deadline:
            time.sleep(0.1)
        probe.close()
        return args.replies * batch * 256 * 4, sock

    def idle(handshake: bytes):
        def run(url, port, pid):
            spare = args.max_open_files - len(os.listdir(f"/proc/{pid}/fd"))
            socks = idle_connections("127.0.0.1", port, min(args.idle, spare + 5), handshake)
            time.sleep(0.5)
            return len(handshake) * len(socks), socks

        return run

    probes = [
        ("flood, NULL handshake", flood(null_handshake()), None),
        ("flood, PLAIN wrong token", flood(plain_handshake(b"wrong")), None),
        (f"unread replies, {args.replies} x {args.reply_mib} MiB", hog, None),
        (f"idle, NULL handshake ({args.idle})", idle(null_handshake()), args.max_open_files),
        (f"idle, silent ({args.idle})", idle(b""), args.max_open_files),
    ]
    print(
        f"# {platform.node()} {platform.machine()}, {os.cpu_count()} CPUs, "
        f"torch {torch.__version__}, load average {os.getloadavg()[0]:.2f}"
    )
    print(
        f"{'probe':38} {'sent MB':>9} {'RSS before':>11} {'peak':>8} {'after':>8} {'growth':>8} "
        f"{'client s':>9}"
    )
    with tempfile.TemporaryDirectory() as tmp:
        token_file = Path(tmp) / "token"
        token_file.write_text(token)
        for name, probe, max_open_files in probes:
            proc, url = start_server(token_file, 1, 1, 2000.0, max_open_files)
            try:
                port = int(url.rsplit(":", 1)[1])
                time.sleep(1.0)
                before, peak = rss_bytes(proc.pid), PeakRss(proc.pid)
                sent, held = probe(url, port, proc.pid)
                time.sleep(1.0)
                after, top = rss_bytes(proc.pid), peak.stop()
                client_s = serve_client(url, token)
                if held is not None:
                    for s in held if isinstance(held, list) else [held]:
                        s.close()
                print(
                    f"{name:38} {sent / MB:9.1f} {before / MB:9.1f} MB {top / MB:8.1f} "
                    f"{after / MB:8.1f} {(after - before) / MB:+8.1f} {client_s:9.2f}",
                    flush=True,
                )
            finally:
                proc.kill()
                proc.wait()
        for busy_poll_us in (2000.0, 0.0):
            knocking(token_file, busy_poll_us, args.knock_seconds)
    print(f"# load average {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
