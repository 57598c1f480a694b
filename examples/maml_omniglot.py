"""Few-shot Omniglot with MAML on every backend, from Python.

Loads the bundled meta-trained checkpoint, draws unseen 5-way 5-shot test tasks, deploys the
network on each registered backend through ``nmhw.deploy`` and adapts the dense head on-chip
with 4 delta-rule updates, printing query accuracy after each update.

    python examples/maml_omniglot.py [--tasks 20] [--model 32bit-noise|32bit|4bit]
    python examples/maml_omniglot.py --checkpoint runs/maml-authors.pt   # `l2l maml import`
"""

from __future__ import annotations

import argparse
from pathlib import Path

from l2l.maml.evaluate import (
    BUNDLED_MODELS,
    bundled_checkpoint,
    evaluate_checkpoint,
    load_meta_trained,
)
from l2l.maml.train import model_label
from nmhw import available_backends


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", type=int, default=20)
    parser.add_argument("--model", choices=BUNDLED_MODELS, default=BUNDLED_MODELS[0])
    parser.add_argument("--checkpoint", type=Path, help="any MAML checkpoint instead of --model")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    checkpoint = args.checkpoint or bundled_checkpoint(args.model)
    meta = load_meta_trained(checkpoint)
    print(f"model {model_label(meta.config)} ({checkpoint}), {meta.iteration} meta-iterations, "
          f"{args.tasks} test tasks")
    for backend in [b for b in ("ideal", "quantized", "pcm") if b in available_backends()]:
        # the same test tasks on every backend (seeded); the checkpoint's inner-loop settings
        result = evaluate_checkpoint(checkpoint, backend=backend, tasks=args.tasks, seed=args.seed)
        steps = "  ".join(f"{100 * a:5.1f}" for a in result.accuracy)
        print(
            f"{backend:10s} accuracy after 0..4 updates: {steps}   devices/update {result.public()['devices_per_update']}"
        )


if __name__ == "__main__":
    main()
