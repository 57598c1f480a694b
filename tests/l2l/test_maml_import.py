"""``l2l maml import``: the authors' weights mapped exactly, recorded, refused if hostile."""

from __future__ import annotations

import hashlib
import json
import os
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from l2l.cli import main
from l2l.maml.evaluate import bundled_checkpoint, load_meta_trained
from l2l.maml.importer import KERNELS, authors_model, import_authors_maml
from l2l.provenance import AUTHORS_COMMIT, AUTHORS_REPOSITORY
from nmhw.errors import StateError

SHARED = Path(__file__).resolve().parents[3] / "shared"
AUTHORS_MAML = SHARED / "authors-checkpoints" / "omniglot-maml.pickle"


@pytest.fixture(scope="module")
def authors_maml() -> Path:
    if not AUTHORS_MAML.is_file():
        pytest.skip("shared/authors-checkpoints/omniglot-maml.pickle not beside the repo")
    return AUTHORS_MAML


def _random_weights(seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    shapes = [(3, 3, 1, 56), *[(3, 3, 56, 56)] * 3]
    weights = {
        n: rng.normal(size=s).astype(np.float32) for n, s in zip(KERNELS, shapes, strict=True)
    }
    return weights | {"kernel5": rng.normal(size=(56, 5)).astype(np.float32)}


def _their_conv(x: np.ndarray, kernel: np.ndarray) -> np.ndarray:
    """The authors' ConvLayer, transcribed: patches of the zero-padded (H, W, C) image around
    centres range(1, H + 1, 2) in (kh, kw, c) order, times the kernel reshaped to (9 · C, out)."""
    h, w, c = x.shape
    padded = np.pad(x, ((1, 1), (1, 1), (0, 0)))
    rows = []
    for ch in range(1, h + 1, 2):
        for cw in range(1, w + 1, 2):
            rows.append([padded[ch + kh - 1, cw + kw - 1, kc]
                         for kh in range(3) for kw in range(3) for kc in range(c)])  # fmt: skip
    out = np.asarray(rows, dtype=np.float64) @ kernel.reshape(9 * c, -1).astype(np.float64)
    return out.reshape(len(range(1, h + 1, 2)), len(range(1, w + 1, 2)), -1)


@pytest.mark.parametrize(("layer", "side"), [(0, 28), (1, 14), (2, 7), (3, 4)])
def test_each_conv_computes_their_convolution_of_the_hwio_kernel(layer, side):
    weights = _random_weights()
    conv = [m for m in authors_model(weights).features if isinstance(m, nn.Conv2d)][layer]
    assert conv.bias is None
    x = np.random.default_rng(1).random((side, side, conv.in_channels)).astype(np.float32)
    ours = conv(torch.from_numpy(x).permute(2, 0, 1)[None])[0].permute(1, 2, 0).detach().numpy()
    want = _their_conv(x, weights[KERNELS[layer]])
    assert ours.shape == want.shape  # 28 → 14 → 7 → 4 → 2, as their out_height
    np.testing.assert_allclose(ours, want, rtol=1e-4, atol=1e-4)


def test_the_head_multiplies_features_by_kernel5():
    weights = _random_weights()
    model = authors_model(weights)
    h = torch.randn(3, 56)
    np.testing.assert_allclose(model.head(h).detach().numpy(), h.numpy() @ weights["kernel5"],
                               rtol=1e-5, atol=1e-5)  # fmt: skip


def test_wrong_layouts_are_one_line_errors():
    weights = _random_weights()
    weights["kernel2"] = weights["kernel2"].transpose(3, 2, 1, 0)[:, :, :, :3]
    with pytest.raises(StateError, match=r"kernel2 is \(56, 56, 3, 3\), wanted \(3, 3, 56, 56\)"):
        authors_model(weights)
    with pytest.raises(StateError, match="unexpected bias1"):
        authors_model(_random_weights() | {"bias1": np.zeros(56, np.float32)})


def test_the_bundle_records_semantics_and_provenance(authors_maml):
    state = import_authors_maml(authors_maml, "l2l maml import ...")
    config = state["config"]
    assert config["network"] == {"conv_bias": False, "batch_norm_eps": 1e-3}
    assert config["resize"] == "tf-bilinear"
    origin = config["imported_from"]
    assert origin["repository"] == AUTHORS_REPOSITORY and origin["commit"] == AUTHORS_COMMIT
    assert origin["file"] == "omniglot-maml.pickle"
    assert origin["path"] == "few_shot_image_classification/checkpoints/pretrained-weights.pickle"
    assert origin["sha256"] == hashlib.sha256(authors_maml.read_bytes()).hexdigest()
    assert state["iteration"] == 0 and not any(k.endswith(".bias") for k in state["model"])


def test_cli_refuses_a_pickle_that_would_run_code_in_one_line(tmp_path, monkeypatch, capsys):
    class RunsCode:
        def __reduce__(self):
            return (os.system, ("touch SHOULD-NOT-EXIST",))

    monkeypatch.chdir(tmp_path)
    (tmp_path / "hostile.pickle").write_bytes(pickle.dumps([RunsCode()]))
    assert main(["maml", "import", "hostile.pickle", "--out", "bundle.pt"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "refused" in err and "not on the allow-list" in err
    assert not (tmp_path / "SHOULD-NOT-EXIST").exists() and not (tmp_path / "bundle.pt").exists()


def test_an_imported_bundle_evaluates_through_the_normal_commands(
    authors_maml, omniglot_dir, tmp_path, monkeypatch, capsys
):
    monkeypatch.setenv("NMHW_DATA_DIR", str(omniglot_dir))
    bundle = tmp_path / "authors.pt"
    assert main(["maml", "import", str(authors_maml), "--out", str(bundle)]) == 0
    meta = load_meta_trained(bundle)
    assert meta.model.features[0].bias is None and meta.model.features[2].eps == 1e-3
    capsys.readouterr()
    evaluate = ["maml", "evaluate", "--checkpoint", str(bundle), "--tasks", "3", "--json"]
    assert main([*evaluate, "--backend", "ideal"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["model"] == "authors' 32-bit" and result["tasks"] == 3
    assert result["imported_from"]["commit"] == AUTHORS_COMMIT
    assert result["accuracy"][0] == pytest.approx(0.2) and result["accuracy"][-1] >= 0.8
    assert main(["maml", "train", "--out", str(tmp_path / "run"), "--resume", str(bundle)]) == 1
    assert "cannot be resumed" in capsys.readouterr().err
    tune = tmp_path / "tuned"
    train = ["maml", "train", "--out", str(tune), "--init-from", str(bundle), "--iterations", "1",
             "--meta-batch", "2", "--val-every", "0", "--no-progress"]  # fmt: skip
    assert main(train) == 0  # a fresh run from their weights computes what they were trained to
    capsys.readouterr()
    assert main(["maml", "info", str(tune / "checkpoint.pt")]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["config"]["network"] == {"conv_bias": False, "batch_norm_eps": 1e-3}
    assert info["config"]["resize"] == "tf-bilinear" and info["config"]["imported_from"] is None
    assert info["initialized_from"]["model"] == "authors' 32-bit"


def test_the_report_evaluates_an_import_beside_their_codes_figures(
    authors_maml, omniglot_dir, tmp_path, monkeypatch, capsys
):
    monkeypatch.setenv("NMHW_DATA_DIR", str(omniglot_dir))
    bundle = tmp_path / "authors.pt"
    assert main(["maml", "import", str(authors_maml), "--out", str(bundle)]) == 0
    ours = str(bundled_checkpoint("32bit"))
    out = tmp_path / "docs" / "results-maml.md"
    report = ["maml", "report", "--out", str(out), "--checkpoints", ours, "--backends",
              "ideal", "--tasks", "2", "--authors-tasks", "3", "--authors-backends",
              "quantized"]  # fmt: skip
    capsys.readouterr()
    assert main([*report, "--authors", ours]) == 1  # refused before anything is evaluated
    assert "is not an import of the authors' weights" in capsys.readouterr().err
    assert not out.exists()

    assert main([*report, "--authors", str(bundle)]) == 0
    text = out.read_text()
    section = text[text.index("## The authors' released weights") : text.index("## Protocol")]
    assert AUTHORS_COMMIT in section and "network.conv_bias: false" in section
    for run in ("ours, `ideal` | 3 | 0 |", "ours, `ideal`, `--draw authors` | 3 | 0 |",
                "ours, `quantized` | 3 | 0 |", "their code, software | 500 |"):  # fmt: skip
        assert f"| {run}" in section
    assert "After update 4, `ideal` reaches" in section
    raw = json.loads(out.with_suffix(".json").read_text())
    assert [r["run"] for r in raw["authors"]][2] == "ours, `quantized`"
    assert all(r["tasks"] == 3 and r["accuracy"][0] == pytest.approx(0.2) for r in raw["authors"])
