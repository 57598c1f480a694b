"""Seconds per natural e-prop outer iteration (episode + loss + backward), fast vs straightforward.

Full model: 800-neuron LSG (30 % ALIF), 250-neuron trainee, refractoriness, rate regularisation,
the kinematics loss; both implementations measured side by side in one run.

    python benchmarks/bench_eprop.py --batch 16 90 --repeats 3 --threads 2 [--bf16-backward]

Goal (issue 6): ≤ 1.5 s at batch 90 on 2 cores, ≥ 3× faster than the straightforward loop.
``--bf16-backward`` also times the fast version with the LSG's backward recurrence in bfloat16
(not exact; see ``l2l.eprop.recurrent.spiking_run``). Besides wall-clock seconds it reports the
process's CPU seconds per iteration, which other jobs on a shared machine disturb less.
"""

from __future__ import annotations

import argparse
import functools
import os
import platform
import statistics
import time

import torch

from l2l.eprop.natural_eprop import meta_loss, run_episode
from l2l.eprop.networks import LearningSignalGenerator, Trainee
from l2l.eprop.reference import straightforward_episode
from l2l.eprop.task import sample_tasks


def seconds_per_iteration(episode_fn, trainee, lsg, tasks, repeats: int) -> tuple[float, float]:
    """Median wall-clock and CPU seconds of one outer iteration."""
    times, cpu = [], []
    for _ in range(repeats + 1):  # the first run warms up allocators and is dropped
        start, start_cpu = time.perf_counter(), time.process_time()
        loss, _ = meta_loss(episode_fn(trainee, lsg, tasks), tasks)
        loss.backward()
        times.append(time.perf_counter() - start)
        cpu.append(time.process_time() - start_cpu)
    return statistics.median(times[1:]), statistics.median(cpu[1:])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batch", type=int, nargs="+", default=[16, 90])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--skip-straightforward", action="store_true",
                        help="time only the fast version (the plain loop needs ~6 GB at batch 90)")
    parser.add_argument("--bf16-backward", action="store_true",
                        help="also time the fast version with the LSG's backward recurrence in bfloat16")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    g = torch.Generator().manual_seed(0)
    trainee, lsg = Trainee(g), LearningSignalGenerator(g)
    print(f"{platform.machine()}, {os.cpu_count()} CPUs, torch {torch.__version__}, {args.threads} thread(s), "
          f"median of {args.repeats}, load average {os.getloadavg()[0]:.2f} at start")
    print("s/it = wall-clock seconds (CPU seconds) per outer iteration")
    columns = ["fast"] + (["fast bf16-bw"] if args.bf16_backward else []) + ([] if args.skip_straightforward else ["plain"])
    print(f"{'batch':>5} " + " ".join(f"{c + ' s/it':>18}" for c in columns) + f" {'speed-up':>9} {'load':>5}")
    episodes = {"fast": run_episode, "fast bf16-bw": functools.partial(run_episode, bf16_backward=True),
                "plain": straightforward_episode}
    for batch in args.batch:
        tasks = sample_tasks(batch, g)
        measured = {c: seconds_per_iteration(episodes[c], trainee, lsg, tasks, args.repeats) for c in columns}
        speed_up = f"{measured['plain'][0] / measured['fast'][0]:>8.1f}×" if "plain" in measured else f"{'-':>9}"
        cells = " ".join(f"{f'{w:.2f} ({c:.2f})':>18}" for w, c in measured.values())
        print(f"{batch:>5} {cells} {speed_up} {os.getloadavg()[0]:>5.2f}", flush=True)


if __name__ == "__main__":
    main()
