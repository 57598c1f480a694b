"""Speed of the ``pcm`` core against ``ideal`` on one 256 × 256 array, measured side by side.

    python benchmarks/bench_pcm.py [--threads 2] [--repeats 30] [--preset hermes]
                                   [--batches 1 100 4096]

Prints median matvec times of ``ideal`` and ``pcm`` at batch 1, 100 and 4096 (timed in alternating
blocks, so machine load hits all alike) and their ratio (goal: ≤ 3× at batch ≥ 100), the same for a
``pcm`` core that draws fresh read noise (``read_noise_draws="fresh"``), and the median time to
program a full array with program-and-verify (goal: < 1 s).
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from timing import block_medians

from nmhw import create_core


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--preset", default="hermes", choices=["hermes", "pcmlike"])
    ap.add_argument("--phases", type=int, default=4, choices=[1, 4])
    ap.add_argument(
        "--batches", type=int, nargs="+", default=[1, 100, 4096], help="batch sizes to time"
    )
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    gen = torch.Generator().manual_seed(0)
    w = torch.rand(256, 256, generator=gen) * 2 - 1
    ideal = create_core("ideal", seed=0)
    options = {"preset": args.preset, "mvm_phases": args.phases}
    pcm = create_core("pcm", seed=0, **options)
    fresh = create_core("pcm", seed=0, read_noise_draws="fresh", **options)
    for core in (ideal, pcm, fresh):
        core.program(w)
    pcm.advance_time(3600.0)
    fresh.advance_time(3600.0)
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} threads, preset {args.preset}, "
        f"{args.phases}-phase, median of {args.repeats}; pcm draws its read noise "
        f"{pcm.config.read_noise_draws!r} (a table window on CPU), the last column fresh"
    )
    print("| batch | ideal matvec | pcm matvec | ratio | pcm, fresh draws | ratio |")
    print("|---:|---:|---:|---:|---:|---:|")
    for batch in args.batches:
        x = torch.rand(batch, 256, generator=gen) * 2 - 1
        t_ideal, t_pcm, t_fresh = block_medians(
            [lambda c=core, x=x: c.matvec(x) for core in (ideal, pcm, fresh)], args.repeats
        )
        print(
            f"| {batch} | {t_ideal * 1e6:.0f} µs | {t_pcm * 1e6:.0f} µs | {t_pcm / t_ideal:.2f}× "
            f"| {t_fresh * 1e6:.0f} µs | {t_fresh / t_ideal:.2f}× |"
        )
    times = []
    for seed in range(max(3, args.repeats // 6)):
        core = create_core("pcm", seed=seed, preset=args.preset)
        t0 = time.perf_counter()
        report = core.program(w)
        times.append(time.perf_counter() - t0)
    print(
        f"program-and-verify of 256 × 256 (262,144 devices): "
        f"median {statistics.median(times) * 1e3:.0f} ms "
        f"over {len(times)} arrays; {report.counters['pulses']:.0f} pulses, "
        f"{report.counters['devices_unconverged']:.0f} devices out of budget"
    )


if __name__ == "__main__":
    main()
