"""The authors' released MAML weights in ``docs/results-maml.md``: evaluated on our backends
(after ``l2l maml import``) and set beside the figures their own code gives."""

from __future__ import annotations

import os

from l2l.maml.evaluate import evaluate_checkpoint
from l2l.maml.result import EvaluationResult
from l2l.maml.train import read_maml_checkpoint
from l2l.reporting import percent_interval

AUTHORS_BACKENDS = ("pcm", "pcm:preset=pcmlike")

AUTHORS_IN_THEIR_CODE = (
    "| their code, software | 500 | – | 20.0 | 35.8 | 88.8 | 97.4 | 98.2 (a second run: 98.4) |",
    "| their code, their PCM noise model | 500 | – | – | – | – | – | 97.6 (98.0) |",
)
"""Their code's figures on this kind of machine (shared/authors-checkpoints/README.md)."""

AUTHORS_SEMANTICS = """\
What their network computes beyond its weights is in the checkpoint's config (`l2l maml \
info`), not in forks of the code: `network.conv_bias: false` (their convs have none: 9 + 3 × 504 \
crossbar rows), `network.batch_norm_eps: 0.001` (Keras' default; our models use PyTorch's 1e-5), \
`resize: tf-bilinear` (their `tf.image.resize` interpolates without antialiasing; our models see \
PIL's antialiased bilinear filter), and `imported_from` (file name, sha256, repository, commit, \
path). Their HWIO kernels become PyTorch's OIHW by a transpose, no flip: their im2col is a plain \
cross-correlation with zero padding 1 and stride 2 (`tests/l2l/test_maml_import.py` checks every \
layer against a transcription of it).

`--draw authors` draws the test tasks as their evaluation does (`omniglot_v2.py`, run with \
`--batch_size=1`, so statistics per task as here): classes with replacement, and all five query \
slots of a class hold one image, so the query batch norm sees five images, one per class. Our \
default tasks have distinct classes and 25 distinct query images."""

AuthorsRow = tuple[str, EvaluationResult]
"""One evaluation of the authors' imported weights: how it was run, and its result."""


def evaluate_authors(
    authors: str | os.PathLike[str],
    specs: dict[str, tuple[str, dict]],
    tasks: int,
    seed: int,
    data_dir: str | os.PathLike[str] | None,
) -> list[AuthorsRow]:
    """The imported weights in software (first), in software on the tasks drawn as the authors'
    evaluation draws them, and on each backend of ``specs``."""

    def run(backend: str, config: dict, draw: str = "distinct") -> EvaluationResult:
        return evaluate_checkpoint(
            authors,
            backend=backend,
            backend_config=config,
            tasks=tasks,
            seed=seed,
            data_dir=data_dir,
            draw=draw,
        )

    return [
        ("ours, `ideal`", run("ideal", {})),
        ("ours, `ideal`, `--draw authors`", run("ideal", {}, draw="authors")),
        *((f"ours, `{spec}`", run(*parsed)) for spec, parsed in specs.items()),
    ]


def imported_from(authors: str | os.PathLike[str]) -> dict:
    """Where the imported weights in ``authors`` came from; refused if it is not an import."""
    source = read_maml_checkpoint(authors)["config"].get("imported_from")
    if source is None:
        raise ValueError(
            f"{authors} is not an import of the authors' weights: write one with `l2l maml "
            "import ../shared/authors-checkpoints/omniglot-maml.pickle --out FILE`"
        )
    return source


def authors_section(
    authors: str | os.PathLike[str], source: dict, rows: list[AuthorsRow], seed: int
) -> list[str]:
    """The authors' released weights (``authors``, a checkpoint of ``l2l maml import`` from
    ``source``) on our backends, next to their own code's figures."""
    table = [
        "| run | tasks | seed | " + " | ".join(f"step {s}" for s in range(5)) + " |",
        "|---|---|---|" + "---|" * 5,
    ]
    for label, r in rows:
        cells = " | ".join(percent_interval(a, c) for a, c in zip(r.accuracy, r.ci95, strict=True))
        table.append(f"| {label} | {r.tasks} | {seed} | {cells} |")
    return [
        "## The authors' released weights",
        "",
        (
            "The study's authors released their meta-trained 32-bit model "
            f"(`{source['path']}` of {source['repository']} at commit {source['commit']}, "
            f"sha256 {source['sha256'][:12]}…, copied to "
            f"`../shared/authors-checkpoints/{source['file']}`). `l2l maml import` reads it "
            "with an allow-list unpickler (a pickle that names anything else is refused in one "
            f"line and nothing in it runs) and wrote `{authors}` (`l2l maml import "
            f"../shared/authors-checkpoints/{source['file']} --out {authors}`), which every "
            "`l2l maml` command, `l2l demo --maml-checkpoint` and `examples/maml_omniglot.py "
            "--checkpoint` take on every backend."
        ),
        "",
        AUTHORS_SEMANTICS,
        "",
        (
            "Query accuracy (%, mean ± 95 % interval over tasks) after 0–4 updates; the authors' "
            "rows are their code on this kind of machine "
            "(`../shared/authors-checkpoints/README.md`, 500 tasks, about ±0.5 points):"
        ),
        "",
        *table,
        *AUTHORS_IN_THEIR_CODE,
        "",
        _after_last_update(rows),
        "",
    ]


def _after_last_update(rows: list[AuthorsRow]) -> str:
    """One sentence comparing each run's accuracy after the last update with software's."""
    software = rows[0][1]
    last = len(software.accuracy) - 1
    others = "; ".join(
        f"{label.removeprefix('ours, ')}: {100 * r.accuracy[last]:.1f} % "
        f"({100 * (r.accuracy[last] - software.accuracy[last]):+.1f} points)"
        for label, r in rows[1:]
    )
    return (
        f"After update {last}, {rows[0][0].removeprefix('ours, ')} reaches "
        f"{100 * software.accuracy[last]:.1f} %; {others}."
    )
