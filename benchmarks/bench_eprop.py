"""Seconds per natural e-prop outer iteration (episode + loss + backward), fast vs straightforward.

Full model: 800-neuron LSG (30 % ALIF), 250-neuron trainee, refractoriness, rate regularisation,
the kinematics loss; both implementations measured side by side in one run.

    python benchmarks/bench_eprop.py --batch 16 90 --repeats 3 --threads 2

Goal (issue 6): ≤ 1.5 s at batch 90 on 2 cores, ≥ 3× faster than the straightforward loop.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

import torch

from l2l.eprop.natural_eprop import meta_loss, run_episode
from l2l.eprop.networks import LearningSignalGenerator, Trainee
from l2l.eprop.reference import straightforward_episode
from l2l.eprop.task import sample_tasks


def seconds_per_iteration(episode_fn, trainee, lsg, tasks, repeats: int) -> float:
    times = []
    for _ in range(repeats + 1):  # the first run warms up allocators and is dropped
        start = time.perf_counter()
        loss, _ = meta_loss(episode_fn(trainee, lsg, tasks), tasks)
        loss.backward()
        times.append(time.perf_counter() - start)
    return statistics.median(times[1:])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batch", type=int, nargs="+", default=[16, 90])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--skip-straightforward", action="store_true",
                        help="time only the fast version (the plain loop needs ~6 GB at batch 90)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    g = torch.Generator().manual_seed(0)
    trainee, lsg = Trainee(g), LearningSignalGenerator(g)
    print(f"{platform.machine()}, {os.cpu_count()} CPUs, torch {torch.__version__}, {args.threads} thread(s), "
          f"median of {args.repeats}, load average {os.getloadavg()[0]:.2f} at start")
    print(f"{'batch':>5} {'fast s/it':>10} {'plain s/it':>11} {'speed-up':>9}")
    for batch in args.batch:
        tasks = sample_tasks(batch, g)
        fast = seconds_per_iteration(run_episode, trainee, lsg, tasks, args.repeats)
        if args.skip_straightforward:
            print(f"{batch:>5} {fast:>10.2f} {'-':>11} {'-':>9}", flush=True)
            continue
        plain = seconds_per_iteration(straightforward_episode, trainee, lsg, tasks, args.repeats)
        print(f"{batch:>5} {fast:>10.2f} {plain:>11.2f} {plain / fast:>8.1f}×", flush=True)


if __name__ == "__main__":
    main()
