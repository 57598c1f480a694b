"""The deployed Omniglot CNN on two cores: cores in parallel vs the same mapping core after core.

    python benchmarks/bench_deploy_parallel.py [--backend quantized] [--batch 500] [--repeats 15]
                                               [--threads 1]

Deploys ``l2l.models.omniglot_cnn`` onto 2 cores (each 505-row conv split across both), then
times full forward passes with ``chip.parallel = True`` (each core's fragments on its own worker
thread) and ``False`` (every fragment on the calling thread), interleaved so that machine load
hits both alike, and prints both medians and their ratio. ``--threads`` is torch's intra-op
thread count: 1 models each simulated core as one compute unit. As a check of the machine
itself, it also times two bare matmuls of one big fragment's size on two threads vs one after
the other: where that shows no gain (a loaded machine), the chip cannot show one either.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time
from concurrent.futures import ThreadPoolExecutor

import torch

from l2l.models import omniglot_cnn
from nmhw.deploy import deploy


def bare_matmuls(repeats: int) -> tuple[float, float]:
    """Medians (two threads, one after the other) of two 24,500 × 253 @ 253 × 56 products."""
    a, w = torch.randn(24_500, 253), torch.randn(253, 56)
    pools = [ThreadPoolExecutor(1), ThreadPoolExecutor(1)]
    times: dict[bool, list[float]] = {True: [], False: []}
    for i in range(repeats + 1):
        start = time.perf_counter()
        for f in [p.submit(torch.mm, a, w) for p in pools]:
            f.result()
        middle = time.perf_counter()
        torch.mm(a, w), torch.mm(a, w)
        if i:
            times[True].append(middle - start)
            times[False].append(time.perf_counter() - middle)
    for p in pools:
        p.shutdown()
    return statistics.median(times[True]), statistics.median(times[False])


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--backend", default="quantized")
    p.add_argument("--batch", type=int, default=500)
    p.add_argument("--repeats", type=int, default=15)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    model = omniglot_cnn()
    x = torch.rand(args.batch, 1, 28, 28, generator=torch.Generator().manual_seed(args.seed))
    chip = deploy(model, backend=args.backend, cores=2, seed=args.seed, calibration=x[:64])
    times: dict[bool, list[float]] = {True: [], False: []}
    outputs = {}
    with torch.no_grad():
        for i in range(args.repeats + 1):
            for parallel in (True, False):
                chip.parallel = parallel
                start = time.perf_counter()
                outputs[parallel] = chip(x)
                if i:  # the first round warms up threads and allocators
                    times[parallel].append(time.perf_counter() - start)
    chip.close()
    assert torch.equal(outputs[True], outputs[False]), (
        "parallel and sequential runs must agree exactly"
    )
    par, seq = statistics.median(times[True]), statistics.median(times[False])
    print(
        f"machine: {platform.machine()} {torch.get_num_threads()} torch thread(s), "
        f"torch {torch.__version__}"
    )
    print(f"backend {args.backend}, batch {args.batch}, {args.repeats} repeats, seed {args.seed}")
    print(f"cores in parallel : median {par * 1e3:8.1f} ms per forward")
    print(f"core after core   : median {seq * 1e3:8.1f} ms per forward")
    print(f"speed-up (sequential / parallel): {seq / par:.2f}x")
    bare_par, bare_seq = bare_matmuls(args.repeats)
    print(
        f"machine check, two bare fragment matmuls: 2 threads {bare_par * 1e3:.1f} ms, "
        f"one after the other {bare_seq * 1e3:.1f} ms ({bare_seq / bare_par:.2f}x)"
    )


if __name__ == "__main__":
    main()
