"""Speed of the ``pcm`` core against ``ideal`` on one 256 × 256 array, measured side by side.

    python benchmarks/bench_pcm.py [--threads 2] [--repeats 30] [--preset hermes]

Prints median matvec times of ``ideal`` and ``pcm`` at batch 1, 100 and 4096 (the two are timed
interleaved, so machine load hits both alike) and their ratio (goal: ≤ 3× at batch ≥ 100), and
the median time to program a full array with program-and-verify (goal: < 1 s).
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from nmhw import create_core


def _median_pair(f, g, repeats: int) -> tuple[float, float]:
    for _ in range(3):
        f(), g()
    tf, tg = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        f()
        t1 = time.perf_counter()
        g()
        t2 = time.perf_counter()
        tf.append(t1 - t0)
        tg.append(t2 - t1)
    return statistics.median(tf), statistics.median(tg)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--preset", default="hermes", choices=["hermes", "pcmlike"])
    ap.add_argument("--phases", type=int, default=4, choices=[1, 4])
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    gen = torch.Generator().manual_seed(0)
    w = torch.rand(256, 256, generator=gen) * 2 - 1
    ideal = create_core("ideal", seed=0)
    pcm = create_core("pcm", seed=0, preset=args.preset, mvm_phases=args.phases)
    ideal.program(w)
    pcm.program(w)
    pcm.advance_time(3600.0)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, preset {args.preset}, "
          f"{args.phases}-phase, median of {args.repeats}")
    print("| batch | ideal matvec | pcm matvec | ratio | of which: read-noise draws alone |")
    print("|---:|---:|---:|---:|---:|")
    for batch in (1, 100, 4096):
        x = torch.rand(batch, 256, generator=gen) * 2 - 1
        t_ideal, t_pcm = _median_pair(lambda: ideal.matvec(x), lambda: pcm.matvec(x), args.repeats)
        t_draw, _ = _median_pair(lambda: torch.randn((batch, 256), generator=gen), lambda: None, args.repeats)
        print(f"| {batch} | {t_ideal * 1e6:.0f} µs | {t_pcm * 1e6:.0f} µs | {t_pcm / t_ideal:.2f}× "
              f"| {t_draw * 1e6:.0f} µs ({t_draw / t_ideal:.2f}× ideal) |")
    times = []
    for seed in range(max(3, args.repeats // 6)):
        core = create_core("pcm", seed=seed, preset=args.preset)
        t0 = time.perf_counter()
        report = core.program(w)
        times.append(time.perf_counter() - t0)
    print(f"program-and-verify of 256 × 256 (262,144 devices): median {statistics.median(times) * 1e3:.0f} ms "
          f"over {len(times)} arrays; {report.counters['pulses']:.0f} pulses, "
          f"{report.counters['devices_unconverged']:.0f} devices out of budget")


if __name__ == "__main__":
    main()
