"""Seconds per natural e-prop outer iteration (episode + loss + backward), fast vs straightforward,
and what bfloat16 does to speed and gradients.

Full model: 800-neuron LSG (30 % ALIF), 250-neuron trainee, refractoriness, rate regularisation,
the kinematics loss, on the authors' trials (249 steps, binary code); every variant is measured
side by side in one run, on the same targets.

    python benchmarks/bench_eprop.py --batch 16 90 --threads 1 --bf16-backward --kept-memory

``--kept-memory`` then times the fast version again with malloc keeping freed memory
(:func:`nmhw.memory.keep_freed_memory`, which the ``l2l`` command line sets), after every
other column of every batch has been timed with the C library's defaults.
``--bf16-backward`` also times the fast version with the LSG's backward recurrence in bfloat16
and prints the gradients' agreement with float32 (cosine and relative error per parameter). The
study's schedule (100,000 iterations) is projected from each batch-90 time. Besides wall-clock
seconds it reports the process's CPU seconds per iteration, which other jobs on a shared machine
disturb less. Whether bfloat16 is native here (AMX / AVX512-BF16) is printed first: without it
torch's bfloat16 matmuls are far slower than float32.
"""

from __future__ import annotations

import argparse
import functools
import os
import platform
import statistics
import time
from pathlib import Path

import torch

from l2l.eprop.config import AUTHORS_TASK
from l2l.eprop.natural_eprop import meta_loss, run_episode
from l2l.eprop.networks import LearningSignalGenerator, Trainee
from l2l.eprop.reference import straightforward_episode
from l2l.eprop.task import sample_tasks
from nmhw.memory import keep_freed_memory
from nmhw.precision import native_bf16

SCHEDULE_ITERATIONS = 100_000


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
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--batch", type=int, nargs="+", default=[16, 90])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument(
        "--skip-straightforward",
        action="store_true",
        help="time only the fast version (the plain loop needs ~6 GB at batch 90)",
    )
    parser.add_argument(
        "--bf16-backward",
        action="store_true",
        help="also time the fast version with the LSG's backward recurrence in bfloat16",
    )
    parser.add_argument(
        "--kept-memory",
        action="store_true",
        help="also time the fast version with malloc keeping freed memory (glibc only)",
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    g = torch.Generator().manual_seed(0)
    trainee, lsg = Trainee(g), LearningSignalGenerator(g)
    print(
        f"{platform.machine()} ({_cpu_model()}), {os.cpu_count()} CPUs, torch {torch.__version__}, "
        f"{args.threads} thread(s), median of {args.repeats}, "
        f"load average {os.getloadavg()[0]:.2f} at start; "
        f"bfloat16 native: {native_bf16('cpu')}"
    )
    print("s/it = wall-clock seconds (CPU seconds) per outer iteration")
    columns = (
        ["fast"]
        + (["fast bf16-bw"] if args.bf16_backward else [])
        + ([] if args.skip_straightforward else ["plain"])
    )
    episodes = {
        "fast": run_episode,
        "fast bf16-bw": functools.partial(run_episode, bf16_backward=True),
        "plain": straightforward_episode,
    }
    tasks = {batch: sample_tasks(batch, g, AUTHORS_TASK) for batch in args.batch}
    measured: dict[int, dict[str, tuple[float, float]]] = {batch: {} for batch in args.batch}
    loads: dict[int, float] = {}
    agreements = {}
    for batch in args.batch:  # every column with the C library's own malloc settings first
        for c in columns:
            measured[batch][c] = seconds_per_iteration(
                episodes[c], trainee, lsg, tasks[batch], args.repeats
            )
        loads[batch] = os.getloadavg()[0]
        if args.bf16_backward:
            agreements[batch] = gradient_agreement(trainee, lsg, tasks[batch])
    if args.kept_memory:
        if not keep_freed_memory():
            raise SystemExit("--kept-memory: this C library is not glibc; nothing to compare")
        columns.append("fast kept-mem")
        print(f"kept-mem: timed last, load average {os.getloadavg()[0]:.2f} at its start")
        for batch in args.batch:
            measured[batch]["fast kept-mem"] = seconds_per_iteration(
                run_episode, trainee, lsg, tasks[batch], args.repeats
            )
    print(
        f"{'batch':>5} "
        + " ".join(f"{c + ' s/it':>18}" for c in columns)
        + f" {'speed-up':>9} {'load':>5}"
    )
    for batch in args.batch:
        row = measured[batch]
        speed_up = f"{row['plain'][0] / row['fast'][0]:>8.1f}×" if "plain" in row else f"{'-':>9}"
        cells = " ".join(f"{f'{w:.2f} ({c:.2f})':>18}" for w, c in row.values())
        print(f"{batch:>5} {cells} {speed_up} {loads[batch]:>5.2f}")
        if batch == 90:
            for c, (wall, _) in row.items():
                print(
                    f"      {c}: {SCHEDULE_ITERATIONS:,} iterations "
                    f"≈ {wall * SCHEDULE_ITERATIONS / 3600:.1f} h"
                )
        if "fast kept-mem" in row:
            print(
                f"      batch {batch}: kept memory / defaults = "
                f"{row['fast kept-mem'][0] / row['fast'][0]:.2f} (wall), "
                f"{row['fast kept-mem'][1] / row['fast'][1]:.2f} (CPU)"
            )
    for batch, rows in agreements.items():
        print(
            f"gradients, bf16 backward against float32, batch {batch}: "
            + "; ".join(f"{name} cos {cos:.6f}, rel. err {rel:.2e}" for name, cos, rel in rows)
        )


def gradient_agreement(trainee, lsg, tasks) -> list[tuple[str, float, float]]:
    """Per parameter: cosine and relative error ‖g_bf16 − g‖ / ‖g‖ of one batch's gradients."""
    named = [
        *(("trainee." + n, p) for n, p in trainee.named_parameters()),
        *(("lsg." + n, p) for n, p in lsg.named_parameters()),
    ]
    grads = []
    for bf16 in (False, True):
        loss, _ = meta_loss(run_episode(trainee, lsg, tasks, bf16_backward=bf16), tasks)
        grads.append(torch.autograd.grad(loss, [p for _, p in named]))
    return [
        (
            name,
            float(
                torch.nn.functional.cosine_similarity(
                    a.double().flatten(), b.double().flatten(), dim=0
                )
            ),
            float((b - a).norm() / a.norm()),
        )
        for (name, _), a, b in zip(named, *grads, strict=True)
    ]


def _cpu_model() -> str:
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return platform.processor() or "unknown CPU"
    return next(
        (line.split(":", 1)[1].strip() for line in lines if line.startswith("model name")),
        "unknown CPU",
    )


if __name__ == "__main__":
    main()
