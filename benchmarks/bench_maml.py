"""Seconds per MAML meta-iteration (Omniglot CNN, 5-way 5-shot, 4 head-only inner steps,
second order, Adam step included) — batched over tasks (``l2l.maml.MAML``) against a plain
per-task loop, measured side by side in one run — and the fraction of this machine's matmul
FLOP rate each reaches.

    python benchmarks/bench_maml.py [--meta-batch 40] [--repeats 5] [--threads 2] [--chunks 0 8]

The variants and the matmul probe run round-robin, once per round, so load from other
processes on a shared machine hits all of them alike; medians over rounds are reported, with
the load average. FLOPs counted: the body's conv multiply-adds (×2) — forward, weight
gradient, and input gradient for every conv but the first (whose input needs none); the head
and the elementwise ops (ReLU, batch norm, pooling) are left out, so the fraction is a lower
bound on arithmetic done, and an honest measure of useful work. The convs alone, on the same
batches, show the ceiling those memory-bound elementwise ops leave room under.
"""

from __future__ import annotations

import argparse
import copy
import os
import statistics
import time
from collections.abc import Callable

import torch
import torch.nn.functional as F

from l2l.maml.algorithm import MAML
from l2l.models import OmniglotCNN
from l2l.omniglot.tasks import TaskBatch


def body_flops_per_image(model: OmniglotCNN, side: int = 28) -> tuple[float, float]:
    """(forward, backward) FLOPs of the conv body per image, 2 per multiply-add."""
    forward, first, x = 0.0, None, torch.zeros(1, 1, side, side)
    for m in model.features:
        y = m(x)
        if isinstance(m, torch.nn.Conv2d):
            conv = 2 * m.in_channels * m.kernel_size[0] * m.kernel_size[1] * y.numel()
            first = conv if first is None else first
            forward += conv
        x = y
    return forward, 2 * forward - first


def batch_of(tasks: int) -> TaskBatch:
    labels = torch.arange(5).repeat_interleave(5).expand(tasks, -1)
    return TaskBatch(
        torch.rand(tasks, 25, 1, 28, 28), labels, torch.rand(tasks, 25, 1, 28, 28), labels
    )


def per_task_loop(
    model: OmniglotCNN, batch: TaskBatch, steps: int = 4, lr: float = 0.1
) -> torch.Tensor:
    """The baseline: one task at a time, plain module calls, second-order head inner loop."""
    total = 0.0
    for t in range(batch.tasks):
        w = model.head.weight
        h_s, h_q = model.embed(batch.support_x[t]), model.embed(batch.query_x[t])
        for _ in range(steps):
            (g,) = torch.autograd.grad(
                F.cross_entropy(h_s @ w.T, batch.support_y[t]), w, create_graph=True
            )
            w = w - lr * g
        total = total + F.cross_entropy(h_q @ w.T, batch.query_y[t])
    return total / batch.tasks


def convs_alone(model: OmniglotCNN, tasks: int, chunk: int) -> Callable[[], None]:
    """Forward and backward of the body's convs only (no ReLU, batch norm or pooling), in
    ``channels_last`` on the image batches the batched path gives them (50 per task)."""
    convs = copy.deepcopy([m for m in model.features if isinstance(m, torch.nn.Conv2d)])
    inputs = [
        torch.rand(50 * min(chunk, tasks - start), 1, 28, 28).clone(
            memory_format=torch.channels_last
        )
        for start in range(0, tasks, chunk)
    ]

    def run() -> None:
        for h in inputs:
            for conv in convs:
                h = conv(h)
            h.backward(torch.ones_like(h))

    return run


def matmul_probe(n: int = 2048) -> tuple[Callable[[], None], float]:
    a, b = torch.randn(n, n), torch.randn(n, n)
    return (lambda: a @ b), 2.0 * n**3


def timed_rounds(
    runs: dict[str, Callable[[], object]], repeats: int
) -> dict[str, tuple[float, float]]:
    """Median (wall, process CPU) seconds of each run over ``repeats`` rounds; every round runs
    each once. CPU time shows how much of the wall time this process actually ran (on a shared
    machine the rest went to other processes — or, with several threads, includes spinning)."""
    for run in runs.values():
        run()  # warm-up
    times: dict[str, list[tuple[float, float]]] = {name: [] for name in runs}
    for _ in range(repeats):
        for name, run in runs.items():
            t0, c0 = time.perf_counter(), time.process_time()
            run()
            times[name].append((time.perf_counter() - t0, time.process_time() - c0))
    return {
        name: (statistics.median(t for t, _ in ts), statistics.median(c for _, c in ts))
        for name, ts in times.items()
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--meta-batch", type=int, default=40)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument(
        "--chunks", type=int, nargs="+", default=[0, 8], help="task_chunk values (0: all)"
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    model = OmniglotCNN()
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    batch = batch_of(args.meta_batch)

    def step(loss_fn: Callable[[], torch.Tensor]) -> Callable[[], None]:
        def run() -> None:
            optimizer.zero_grad()
            loss_fn().backward()
            optimizer.step()

        return run

    runs: dict[str, Callable[[], object]] = {}
    for chunk in args.chunks:
        maml = MAML(model, task_chunk=chunk or None)
        runs[f"batched, task_chunk={chunk or 'all'}"] = step(lambda m=maml: m.meta_loss(batch)[0])
    loop = "per-task loop (baseline)"
    runs[loop] = step(lambda: per_task_loop(model, batch))
    for chunk in args.chunks:
        runs[f"convs alone, task_chunk={chunk or 'all'}"] = convs_alone(
            model, args.meta_batch, chunk or args.meta_batch
        )
    probe, probe_flops = matmul_probe()
    runs["matmul"] = probe
    load_before = os.getloadavg()[0]
    timings = timed_rounds(runs, args.repeats)
    load_after = os.getloadavg()[0]
    rate = probe_flops / timings.pop("matmul")[0]
    images = args.meta_batch * 50
    forward, backward = body_flops_per_image(model)
    work = (forward + backward) * images
    print(
        f"threads {args.threads}, meta-batch {args.meta_batch} ({images} images), "
        f"{args.repeats} rounds, load average {load_before:.2f} → {load_after:.2f}"
    )
    print(
        f"matmul 2048³ fp32: {rate / 1e9:.1f} GFLOP/s; body conv work "
        f"{work / 1e9:.2f} GFLOP per iteration ({forward / 1e6:.2f} + {backward / 1e6:.2f} "
        "MFLOP per image, forward + backward)"
    )
    for name, (t, cpu) in timings.items():
        versus_loop = "" if name.startswith("convs") else f"  {timings[loop][0] / t:5.2f}× the loop"
        print(
            f"{name:28s} {t:7.3f} s/iteration (CPU {cpu:6.3f} s)  "
            f"{1e3 * t / args.meta_batch:6.1f} ms/task  {100 * work / t / rate:5.1f} % of matmul "
            f"rate{versus_loop}"
        )


if __name__ == "__main__":
    main()
