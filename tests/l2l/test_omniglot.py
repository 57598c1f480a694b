"""Omniglot loader (finding, verifying, downloading, caching) and the task sampler."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from l2l.omniglot import data as og
from l2l.omniglot.tasks import TaskSampler


@pytest.fixture
def isolated(monkeypatch, tmp_path):
    """No data anywhere: an empty cache, no NMHW_DATA_DIR, no network."""
    monkeypatch.setenv("NMHW_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.delenv("NMHW_DATA_DIR", raising=False)

    def offline(url):
        raise OSError("network unreachable")

    monkeypatch.setattr(og, "_fetch", offline)
    return tmp_path


def _fake_tree(root: Path, drawers: int = og.DRAWERS) -> None:
    """One alphabet with one character per split, 105 × 105 binary PNGs (white background)."""
    for split, alphabet in (("images_background", "Alpha"), ("images_evaluation", "Beta")):
        folder = root / split / alphabet / "character01"
        folder.mkdir(parents=True)
        for d in range(drawers):
            arr = np.ones((105, 105), dtype=bool)
            arr[10 + d : 60 + d, 50:55] = False  # a stroke
            Image.fromarray(arr).save(folder / f"0001_{d + 1:02d}.png")


def test_shared_zips_pass_verification(omniglot_dir):
    for name in og.ZIP_NAMES:
        og.verify_zip(omniglot_dir / f"{name}.zip", name)


def test_corrupt_zip_is_rejected(tmp_path):
    bad = tmp_path / "images_background.zip"
    bad.write_bytes(b"not omniglot")
    with pytest.raises(og.ChecksumError, match="checksum"):
        og.verify_zip(bad, "images_background")


def test_download_verifies_before_keeping(omniglot_dir, tmp_path):
    good = (omniglot_dir / "images_evaluation.zip").read_bytes()
    path = og.download("images_evaluation", tmp_path, fetch=lambda url: good)
    assert path.read_bytes() == good and "brendenlake/omniglot" in og.OFFICIAL_URL
    with pytest.raises(og.ChecksumError):
        og.download("images_background", tmp_path, fetch=lambda url: b"truncated")
    assert not (tmp_path / "images_background.zip").exists()
    assert not list(tmp_path.glob(".*partial"))


def test_missing_data_offline_gives_clear_error(isolated):
    with pytest.raises(og.DataNotFoundError, match="--data-dir"):
        og.load_omniglot()


def test_extracted_folder_is_preprocessed_and_cached(isolated):
    _fake_tree(isolated / "raw")
    data = og.load_omniglot(isolated / "raw")
    assert data.images.shape == (2, 20, 28, 28) and data.images.dtype == torch.uint8
    assert data.background.tolist() == [True, False]
    assert data.alphabets == ("Alpha", "Beta")
    assert data.images.float().mean() / 255 > 0.8  # not inverted: background stays 1
    assert data.images.min() < 128  # the stroke survives the resize
    assert len(list(og.cache_dir().glob("omniglot-28x28-*.pt"))) == 1
    again = og.load_omniglot()  # with no folder named nor found, the cache stands in (logged)
    assert torch.equal(again.images, data.images)


def test_incomplete_character_is_an_error(isolated):
    _fake_tree(isolated / "raw", drawers=19)
    with pytest.raises(og.StateError, match="expected 20"):
        og.load_omniglot(isolated / "raw")


def test_real_omniglot_splits(omniglot_dir, monkeypatch):
    monkeypatch.setenv("NMHW_DATA_DIR", str(omniglot_dir))
    data = og.load_omniglot()
    assert data.images.shape == (1623, 20, 28, 28)
    assert int(data.background.sum()) == 964
    train, test = og.split_classes(data, "background")
    assert (len(train), len(test)) == (964, 659)
    train, test = og.split_classes(data, "finn")
    assert (len(train), len(test)) == (1200, 423)
    with pytest.raises(og.ConfigError):
        og.split_classes(data, "vinyals")


def _identified_images(classes: int = 12) -> torch.Tensor:
    """Image (c, d) has pixel (0, 0) = c and (0, 1) = d, so draws can be traced back."""
    images = torch.full((classes, 20, 28, 28), 255, dtype=torch.uint8)
    images[:, :, 0, 0] = torch.arange(classes).view(-1, 1)
    images[:, :, 0, 1] = torch.arange(20).view(1, -1)
    return images


def test_sampler_distinct_classes_and_images():
    sampler = TaskSampler(_identified_images(), ways=5, shots=5, queries=5, seed=3)
    b = sampler.sample(8)
    assert b.support_x.shape == (8, 25, 1, 28, 28) and b.query_x.shape == (8, 25, 1, 28, 28)
    for t in range(8):
        s_cls = (b.support_x[t, :, 0, 0, 0] * 255).round().long().view(5, 5)
        q_cls = (b.query_x[t, :, 0, 0, 0] * 255).round().long().view(5, 5)
        assert len(set(s_cls[:, 0].tolist())) == 5  # distinct classes
        assert (s_cls == s_cls[:, :1]).all() and torch.equal(q_cls[:, 0], s_cls[:, 0])
        for n in range(5):  # each label holds one class; support and query images disjoint
            assert (b.support_y[t].view(5, 5)[n] == n).all() and (
                b.query_y[t].view(5, 5)[n] == n
            ).all()
            drawers = (b.support_x[t, 5 * n : 5 * n + 5, 0, 0, 1] * 255).round().tolist()
            drawers += (b.query_x[t, 5 * n : 5 * n + 5, 0, 0, 1] * 255).round().tolist()
            assert len(set(drawers)) == 10


def test_sampler_draws_as_the_authors_evaluation_when_asked():
    b = TaskSampler(_identified_images(), seed=3, draw="authors").sample(40)

    def ids(x: torch.Tensor, pixel: int) -> torch.Tensor:
        return (x[:, :, 0, 0, pixel] * 255).round().long().view(40, 5, 5)

    s_cls, q_cls = ids(b.support_x, 0), ids(b.query_x, 0)
    assert torch.equal(s_cls, q_cls) and (s_cls == s_cls[..., :1]).all()
    repeated = [len(set(s_cls[t, :, 0].tolist())) < 5 for t in range(40)]
    assert any(repeated)  # classes with replacement: 12 classes, 40 tasks
    s_img, q_img = ids(b.support_x, 1), ids(b.query_x, 1)
    assert (q_img == q_img[..., :1]).all()  # one query image fills a class's query slots
    assert all(q_img[t, n, 0] not in s_img[t, n] for t in range(40) for n in range(5))
    with pytest.raises(og.ConfigError, match="task draw"):
        TaskSampler(_identified_images(), draw="vinyals")


def test_tf_bilinear_resize_is_half_pixel_interpolation_without_antialiasing():
    """The reference: tf.image.resize (bilinear, antialias=False) samples source coordinate
    (i + ½) · 105/28 − ½ from the four nearest pixels."""
    rng = np.random.default_rng(0)
    image = (rng.random((105, 105)) > 0.5).astype(np.uint8) * 255
    buffer = io.BytesIO()
    Image.fromarray(image).save(buffer, format="PNG")
    coord = np.clip((np.arange(28) + 0.5) * 105 / 28 - 0.5, 0, None)
    lo = np.floor(coord).astype(int)
    hi, frac = np.minimum(lo + 1, 104), coord - lo
    rows = image[lo] * (1 - frac)[:, None] + image[hi] * frac[:, None]
    want = rows[:, lo] * (1 - frac)[None] + rows[:, hi] * frac[None]
    got = og._png_to_array(buffer.getvalue(), "tf-bilinear")
    assert np.abs(got.astype(float) - want).max() <= 0.5 + 1e-3  # rounded to uint8
    antialiased = og._png_to_array(buffer.getvalue(), "pil-bilinear")
    assert np.abs(antialiased.astype(float) - want).mean() > 10  # a different filter
    with pytest.raises(og.ConfigError, match="resize"):
        og.load_omniglot(resize="nearest")


def test_sampler_rotates_whole_classes_by_quarter_turns():
    images = _identified_images()
    b = TaskSampler(images, rotate=True, seed=0).sample(20)
    corners = b.support_x[..., [0, 0, -1, -1], [0, -1, 0, -1]]  # where pixel (0,0) can go
    moved = (corners < 1).float().argmax(-1).view(20, 5, 5)  # which corner holds the id
    assert (moved == moved[..., :1]).all()  # one rotation per class, shared by its images
    assert len(moved.unique()) == 4  # all four quarter turns occur


def test_sampler_is_seeded_and_resumable():
    images = _identified_images()
    a, b = TaskSampler(images, seed=7), TaskSampler(images, seed=7)
    assert torch.equal(a.sample(4).support_x, b.sample(4).support_x)
    state = a.state()
    first = a.sample(4)
    a.set_state(state)
    assert torch.equal(a.sample(4).query_x, first.query_x)


def test_sampler_rejects_impossible_tasks():
    with pytest.raises(og.ConfigError, match="classes"):
        TaskSampler(_identified_images(4), ways=5)
    with pytest.raises(og.ConfigError, match="images per class"):
        TaskSampler(_identified_images(), shots=15, queries=6)


def _events(monkeypatch):
    """What the loader logs (recorded at its logger: the CLI tests' configure_logging stops
    records reaching caplog)."""
    events = []
    for level in ("info", "warning"):
        monkeypatch.setattr(og.log, level, lambda event, **kw: events.append((event, kw)))
    return events


def test_a_named_folder_without_the_data_is_an_error_and_not_hidden_by_the_cache(
    isolated, monkeypatch
):
    _fake_tree(isolated / "raw")
    og.load_omniglot(isolated / "raw")  # a cache now exists
    (isolated / "wrong").mkdir()
    with pytest.raises(
        og.DataNotFoundError,
        match=r"--data-dir .*wrong: neither that folder nor "
        r"its omniglot/ subfolder holds images_background\.zip",
    ):
        og.load_omniglot(isolated / "wrong")
    monkeypatch.setenv("NMHW_DATA_DIR", str(isolated / "wrong"))
    with pytest.raises(og.DataNotFoundError, match="NMHW_DATA_DIR=.*wrong: .*or its parent"):
        og.load_omniglot()


def test_the_folder_of_the_zips_and_its_parent_are_both_accepted_and_the_files_logged(
    isolated, monkeypatch
):
    _fake_tree(isolated / "data" / "omniglot")
    events = _events(monkeypatch)
    for named in (isolated / "data", isolated / "data" / "omniglot"):
        monkeypatch.setenv("NMHW_DATA_DIR", str(named))
        assert og.load_omniglot().images.shape == (2, 20, 28, 28)
    sources = [kw["files"] for event, kw in events if event == "omniglot_sources"]
    assert sources == [{n: str(isolated / "data" / "omniglot" / n) for n in og.ZIP_NAMES}] * 2
    assert [e for e, _ in events if e.startswith("omniglot_cache")] == [
        "omniglot_cached",
        "omniglot_cache_used",
    ]  # the same files: the same cache


def test_the_cache_is_keyed_on_the_source_files(isolated):
    _fake_tree(isolated / "a")
    _fake_tree(isolated / "b")
    first = og.load_omniglot(isolated / "a")
    png = next((isolated / "b").glob("images_background/*/*/*.png"))
    Image.fromarray(np.zeros((105, 105), dtype=bool)).save(png)  # one image changed
    second = og.load_omniglot(isolated / "b")
    assert len(list(og.cache_dir().glob("omniglot-28x28-*.pt"))) == 2
    assert not torch.equal(first.images, second.images)
