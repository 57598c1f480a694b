import io
import json
import subprocess
import sys
import zipfile

import pytest
import torch

from nmhw.deploy import ModelLoadError, load_model

FACTORY = "l2l.models:omniglot_cnn"


@pytest.fixture
def exported(omniglot, images, tmp_path):
    path = tmp_path / "model.pt2"
    torch.export.save(torch.export.export(omniglot, (images,)), path)
    return path


def test_export_archive(exported, omniglot, images):
    loaded = load_model(exported)
    assert loaded.kind == "export"
    assert loaded.example_input.shape == images.shape
    torch.testing.assert_close(loaded.model.module()(images), omniglot(images))


def test_state_dict_with_factory(omniglot, images, tmp_path):
    path = tmp_path / "weights.pt"
    torch.save(omniglot.state_dict(), path)
    loaded = load_model(path, factory=FACTORY)
    assert loaded.kind == "state_dict" and loaded.source == {"file": str(path), "factory": FACTORY}
    torch.testing.assert_close(loaded.model(images), omniglot(images))
    with pytest.raises(ModelLoadError, match="state_dict, which holds no architecture.*factory="):
        load_model(path)
    with pytest.raises(ModelLoadError, match="does not fit the model built by"):
        torch.save({"head.weight": torch.zeros(5, 56)}, path)
        load_model(path, factory=FACTORY)


def test_factory_alone_and_bad_factories():
    assert load_model(factory=FACTORY).kind == "factory"
    for spec, match in [
        ("l2l.models", "package.module:function"),
        ("no_such_pkg:f", "cannot import"),
        ("l2l.models:OMNIGLOT_CHANNELS", "not callable"),
        ("torch:zeros_like", "failed when called with no arguments"),
        ("torch:get_num_threads", "not a torch.nn.Module"),
    ]:
        with pytest.raises(ModelLoadError, match=match):
            load_model(factory=spec)


def test_pickled_module_needs_trust(omniglot, tmp_path):
    path = tmp_path / "full.pt"
    torch.save(omniglot, path)
    with pytest.raises(
        ModelLoadError,
        match="pickled Python objects.*pickles run arbitrary code.*trust_pickle=True",
    ):
        load_model(path)
    assert load_model(path, trust_pickle=True).kind == "pickle"


@pytest.mark.parametrize(
    "content, match",
    [
        (b"", "the file is empty"),
        (b"\x00garbage" * 50, "corrupt or not a model file"),
        (None, "corrupt or not a model file"),  # a truncated torch.save file
    ],
)
def test_bad_files_give_one_line_errors(content, match, omniglot, tmp_path):
    path = tmp_path / "bad.pt"
    if content is None:
        buffer = io.BytesIO()
        torch.save(omniglot.state_dict(), buffer)
        content = buffer.getvalue()[: len(buffer.getvalue()) // 2]
    path.write_bytes(content)
    with pytest.raises(ModelLoadError, match=match) as info:
        load_model(path, factory=FACTORY)
    assert "\n" not in str(info.value)


def test_a_saved_chip_is_named_as_one_not_a_model(tmp_path):
    """Before: "holds a dict, not a model or a state_dict" for `nmhw deploy chip.pt`."""
    from nmhw.deploy import deploy

    deploy(torch.nn.Linear(4, 2), backend="ideal", cores=1).save(tmp_path / "chip.pt")
    with pytest.raises(ModelLoadError, match=r"saved 'nmhw.deploy/1' file, not a model.*load_chip"):
        load_model(tmp_path / "chip.pt")


def test_missing_file_and_foreign_zip(tmp_path):
    with pytest.raises(ModelLoadError, match="no such file"):
        load_model(tmp_path / "nope.pt2")
    path = tmp_path / "other.zip"
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("readme.txt", "hello")
    with pytest.raises(ModelLoadError, match="corrupt or not a model file"):
        load_model(path)


def test_export_archive_with_a_pickled_payload_is_refused(exported, tmp_path):
    tampered = tmp_path / "tampered.pt2"
    with zipfile.ZipFile(exported) as src, zipfile.ZipFile(tampered, "w") as dst:
        for item in src.infolist():
            data = src.read(item.filename)
            if item.filename.endswith("_weights_config.json"):
                config = json.loads(data)
                next(iter(config["config"].values()))["use_pickle"] = True
                data = json.dumps(config).encode()
            dst.writestr(item, data)
    with pytest.raises(ModelLoadError, match="as a pickled object.*trust_pickle=True"):
        load_model(tampered)


@pytest.mark.parametrize(
    "config", [{"config": {"w": 1}}, {"config": [1]}, [1, 2], {"config": {"w": [1]}}]
)
def test_an_export_archive_config_of_the_wrong_shape_is_one_line(exported, tmp_path, config):
    """Valid JSON of another shape than ``{"config": {fqn: {...}}}`` (before: AttributeError)."""
    tampered = tmp_path / "tampered.pt2"
    with zipfile.ZipFile(exported) as src, zipfile.ZipFile(tampered, "w") as dst:
        for item in src.infolist():
            data = src.read(item.filename)
            if item.filename.endswith("_weights_config.json"):
                data = json.dumps(config).encode()
            dst.writestr(item, data)
    with pytest.raises(ModelLoadError, match="corrupt torch.export archive .*unreadable"):
        load_model(tampered)


def _bomb(path, exported, mib: int):
    """The real archive plus one deflated member of ``mib`` MiB of zeros (about 1 KiB per MiB)."""
    with zipfile.ZipFile(exported) as src, zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as dst:
        for item in src.infolist():
            dst.writestr(item, src.read(item.filename))
        with dst.open("model/data/constants/bomb.pt", "w", force_zip64=True) as member:
            chunk = bytes(1 << 20)
            for _ in range(mib):
                member.write(chunk)
    return path


def test_a_decompression_bomb_is_refused_unread(exported, tmp_path, monkeypatch):
    """Before: the member was inflated (and then refused as 'pickled objects')."""
    bomb = _bomb(tmp_path / "bomb.pt2", exported, 128)
    assert bomb.stat().st_size < 8 << 20
    monkeypatch.setattr(zipfile.ZipFile, "read", lambda *a, **k: pytest.fail("a member was read"))
    with pytest.raises(ModelLoadError, match="decompression bomb"):
        load_model(bomb)


# The peak is VmHWM, which exec resets: ru_maxrss survives exec and would count the forked
# pytest process (over 1 GB late in a full run).
REFUSE_IN_A_PROCESS = """
import re, sys, time
from nmhw.deploy import ModelLoadError, load_model
start = time.monotonic()
try:
    load_model(sys.argv[1])
except ModelLoadError as exc:
    status = open("/proc/self/status").read()
    peak_kib = re.search(r"VmHWM:\\s+(\\d+) kB", status).group(1)
    print(time.monotonic() - start, peak_kib, exc)
"""


@pytest.mark.slow
def test_a_2_gib_bomb_is_refused_under_1_gb(exported, tmp_path):
    """The issue's probe: 2 GiB deflated in about 2 MB (before: 4.45 GB peak, 23 s). The time
    is printed, not asserted (speed belongs in benchmarks; the test above shows nothing is
    inflated)."""
    bomb = _bomb(tmp_path / "bomb.pt2", exported, 2048)
    run = subprocess.run(
        [sys.executable, "-c", REFUSE_IN_A_PROCESS, str(bomb)],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    seconds, peak_kib, message = run.stdout.split(" ", 2)
    assert "decompression bomb" in message
    print(f"refused in {float(seconds):.3f} s, process peak RSS {int(peak_kib) / 1024:.0f} MiB")
    assert int(peak_kib) < 1_000_000
