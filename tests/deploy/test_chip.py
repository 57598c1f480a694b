import pytest
import torch
from torch import nn

from nmhw.deploy import deploy, load_chip
from nmhw.errors import ConfigError, CoreInputError, StateError
from nmhw.registry import available_backends


def rel(a, b):
    return float(torch.linalg.norm(a - b) / torch.linalg.norm(b))


@pytest.mark.parametrize("calibrated", [True, False])
def test_ideal_equals_software_to_float_precision(omniglot, images, calibrated):
    chip = deploy(omniglot, backend="ideal", calibration=images if calibrated else None)
    # The first layer matches to float32 round-off. Later, batch norm divides near-dead
    # channels (std ≈ 0.003) by their std, which magnifies round-off ≈ 250×, so the output
    # is compared at 1e-4.
    assert chip.verify(omniglot, images).layers["features.0"].relative_error < 1e-6
    with torch.no_grad():
        expected = omniglot(images)
        torch.testing.assert_close(chip(images), expected, rtol=1e-4, atol=1e-4)
        assert rel(chip(images), expected) < 1e-4
        h = chip.model.embed(images)  # the software model's methods work on the deployed model
        torch.testing.assert_close(h, omniglot.embed(images), rtol=1e-4, atol=1e-4)
        torch.testing.assert_close(chip.model.head(h), omniglot.head(h), rtol=1e-5, atol=1e-5)


def test_omniglot_on_two_cores_counts_the_study_devices(omniglot, images):
    chip = deploy(omniglot, backend="ideal", calibration=images)
    assert chip.layer_names == ["features.0", "features.3", "features.6", "features.9", "head"]
    assert chip.mapping.cores_used == 2 and chip.mapping.devices_total == 342_720
    assert chip.stats()["devices_programmed"] == 342_720
    for name in ("features.3", "features.6", "features.9"):
        assert chip.mapping.layer(name).cores == (0, 1)


def test_quantized_error_is_small_but_not_zero(omniglot, images):
    chip = deploy(omniglot, backend="quantized", calibration=images)
    report = chip.verify(omniglot, images)
    first = report.layers["features.0"].relative_error
    # 4-bit per-column steps with unbiased stochastic rounding on a 10-row layer: a few percent
    assert 0.005 < first < 0.2
    assert 0 < report.relative_error < 1.0
    assert set(report.layers) == set(chip.layer_names)


def test_head_update_reprograms_only_its_cells(omniglot, images):
    chip = deploy(omniglot, backend="quantized", calibration=images)
    before = chip.stats()["devices_programmed"]
    w = omniglot.head.weight.detach() + 0.05
    report = chip.program_weights("head", w)
    assert (report.cells_programmed, report.devices_programmed) == (280, 1_120)
    assert chip.stats()["devices_programmed"] == before + 1_120
    assert (
        chip.program_weights("head", w).devices_programmed == 0
    )  # unchanged cells are not written
    w2 = w.clone()
    w2[0, :3] += 0.1
    assert chip.program_weights("head", w2).cells_programmed == 3


def test_read_and_program_weights_round_trip_on_ideal(omniglot, images):
    chip = deploy(omniglot, backend="ideal", calibration=images)
    conv = omniglot.features[3]
    torch.testing.assert_close(chip.read_weights("features.3"), conv.weight.detach())
    torch.testing.assert_close(
        chip.read_bias("features.3"), conv.bias.detach(), rtol=1e-6, atol=1e-7
    )
    new_w, new_b = torch.randn_like(conv.weight) * 0.1, torch.randn(56) * 0.1
    report = chip.program_weights("features.3", new_w, bias=new_b)
    assert report.fragments == 2 and report.cells_programmed == 505 * 56
    torch.testing.assert_close(chip.read_weights("features.3"), new_w)
    torch.testing.assert_close(chip.read_bias("features.3"), new_b, rtol=1e-6, atol=1e-7)
    chip.program_weights("features.3", new_w * 2)  # no bias given: the programmed one stays
    torch.testing.assert_close(chip.read_bias("features.3"), new_b, rtol=1e-6, atol=1e-7)
    chip.program_weights("features.3", new_w)
    with torch.no_grad():
        conv.weight.copy_(new_w)
        conv.bias.copy_(new_b)
        torch.testing.assert_close(chip(images), omniglot(images), rtol=1e-4, atol=1e-4)
    with pytest.raises(CoreInputError, match=r"needs weights of shape \(5, 56\)"):
        chip.program_weights("head", torch.zeros(56, 5))
    with pytest.raises(CoreInputError, match="NaN"):
        chip.program_weights("head", torch.full((5, 56), float("nan")))
    with pytest.raises(ConfigError, match="no deployed layer named 'tail'"):
        chip.read_weights("tail")


@pytest.mark.parametrize("batch", [25, 70])  # 70 images: convolutions pipeline in 2 slices
def test_parallel_and_core_after_core_agree_exactly(omniglot, batch):
    x = torch.rand(batch, 1, 28, 28, generator=torch.Generator().manual_seed(2))
    chip = deploy(omniglot, backend="quantized", calibration=x)
    parallel = chip(x)
    chip.parallel = False
    assert torch.equal(chip(x), parallel)
    chip.close()
    exact = deploy(omniglot, backend="ideal", calibration=x)
    with torch.no_grad():
        assert rel(exact(x), omniglot(x)) < 1e-4


def test_save_and_load_restore_outputs_bit_for_bit(omniglot, images, tmp_path):
    chip = deploy(omniglot, backend="quantized", calibration=images, seed=3)
    chip.program_weights("head", omniglot.head.weight.detach() * 0.5)
    path = tmp_path / "chip.pt"
    chip.save(path)
    restored = load_chip(path, model=omniglot)
    assert torch.equal(restored(images), chip(images))
    assert restored.mapping == chip.mapping
    assert restored.stats() == chip.stats()
    assert torch.equal(restored.read_weights("head"), chip.read_weights("head"))
    by_factory = load_chip(path, model="l2l.models:omniglot_cnn")  # host state comes from the file
    assert torch.equal(by_factory(images), chip(images))
    with pytest.raises(StateError, match="pass the model"):
        load_chip(path)


def test_exported_program_deploys_and_restores_without_the_model(omniglot, images, tmp_path):
    ep = torch.export.export(omniglot, (images,))
    chip = deploy(ep, backend="quantized", calibration=images)
    assert chip.layer_names == ["features.0", "features.3", "features.6", "features.9", "head"]
    assert chip.mapping.devices_total == 342_720
    chip.save(tmp_path / "chip.pt")
    assert torch.equal(load_chip(tmp_path / "chip.pt")(images), chip(images))


def test_bad_chip_files(tmp_path, omniglot):
    path = tmp_path / "x.pt"
    path.write_bytes(b"")
    with pytest.raises(StateError, match="empty"):
        load_chip(path, model=omniglot)
    torch.save({"format": "something else"}, path)
    with pytest.raises(StateError, match="not a deployed-chip file"):
        load_chip(path, model=omniglot)


def test_a_chip_file_cannot_choose_where_loading_connects_or_what_it_reads(tmp_path, monkeypatch):
    """A file naming a remote backend with its own url and token file would send that file's
    contents to its host: such options are refused before any core is made."""
    from nmhw.io import load_state, save_state

    chip = deploy(nn.Linear(30, 10), backend="quantized", cores=1)
    chip.save(tmp_path / "chip.pt")
    state = load_state(tmp_path / "chip.pt")
    hostile = {**state, "backend": "remote"}
    hostile["backend_config"] = {"url": "127.0.0.1:9", "token_file": "/etc/passwd", "retries": 0}
    save_state(hostile, tmp_path / "hostile.pt")
    made = []
    monkeypatch.setattr("nmhw.deploy.pipeline.create_core", lambda *a, **k: made.append(a))
    with pytest.raises(StateError, match=r"may not choose \(token_file, url.*backend_config="):
        load_chip(tmp_path / "hostile.pt", model=nn.Linear(30, 10))
    assert made == []


def test_a_saved_chip_restores_its_inert_options_and_the_caller_gives_the_rest(tmp_path):
    model, x = nn.Linear(30, 10), torch.rand(4, 30)
    config = {"weight_bits": 3, "device": "cpu"}
    chip = deploy(model, backend="quantized", cores=1, backend_config=config)
    chip.save(tmp_path / "chip.pt")
    restored = load_chip(tmp_path / "chip.pt", model=model)  # numbers and the torch device
    assert restored.backend_config == config and restored.cores[0].config.weight_bits == 3
    assert torch.equal(restored(x), chip(x))
    given = load_chip(tmp_path / "chip.pt", model=model, backend_config={"weight_bits": 3})
    assert torch.equal(given(x), chip(x))


def test_a_chip_saved_on_a_gpu_names_the_option_to_load_it_elsewhere(tmp_path):
    """Before: "corrupt deployed-chip file" for cores saved on a GPU this machine lacks."""
    from nmhw.io import load_state, save_state

    model = nn.Linear(30, 10)
    deploy(model, backend="quantized", cores=1).save(tmp_path / "chip.pt")
    state = load_state(tmp_path / "chip.pt")
    state["backend_config"] = {**state["backend_config"], "device": "meta"}
    save_state(state, tmp_path / "elsewhere.pt")
    with pytest.raises(StateError, match=r"options .*do not work here .*device.*backend_config="):
        load_chip(tmp_path / "elsewhere.pt", model=model)
    restored = load_chip(tmp_path / "elsewhere.pt", model=model, backend_config={"device": "cpu"})
    assert restored.backend_config["device"] == "cpu"


@pytest.mark.parametrize(
    ("seed", "cores", "match"),
    [(0, -3, "cores must be a positive integer, got -3"), (-1, 2, "seed must be None or")],
)
def test_cores_and_seed_are_checked_before_seeds_are_derived(seed, cores, match):
    """Before: numpy's OverflowError or ValueError from deriving the cores' seeds."""
    with pytest.raises(ConfigError, match=match):
        deploy(nn.Linear(30, 10), backend="ideal", cores=cores, seed=seed)


def test_a_failed_save_leaves_the_old_file(omniglot, images, tmp_path, monkeypatch):
    chip = deploy(omniglot, backend="ideal", calibration=images)
    path = tmp_path / "chip.pt"
    chip.save(path)
    good = path.read_bytes()
    import nmhw.io

    def broken(data, fh=None):
        raise OSError("disk full")

    monkeypatch.setattr(nmhw.io.os, "fsync", broken)
    with pytest.raises(StateError, match=r"cannot write .*chip.pt \(disk full\)"):
        chip.save(path)
    assert path.read_bytes() == good
    assert sorted(p.name for p in tmp_path.iterdir()) == ["chip.pt"]


def test_model_too_large_and_single_layer_models():
    from nmhw.deploy import MappingError

    with pytest.raises(MappingError, match="needs 3 cores: deploy with cores=3"):
        deploy(nn.Linear(600, 200), backend="ideal", cores=2)
    chip = deploy(nn.Linear(600, 200), backend="ideal", cores=3)
    x = torch.randn(4, 600)
    assert chip.mapping.layer("").cores == (0, 1, 2)
    torch.testing.assert_close(chip(x), chip.model(x))


@pytest.mark.skipif("pcm" not in available_backends(), reason="pcm backend not installed")
def test_pcm_plans_like_ideal_and_reports_a_plausible_error(omniglot, images):
    chip = deploy(omniglot, backend="pcm", calibration=images)
    ideal = deploy(omniglot, backend="ideal", calibration=images)
    assert chip.mapping.layers == ideal.mapping.layers
    report = chip.verify(omniglot, images)
    # SPEC §1: ≈ 6–8 % relative MVM error right after programming; the 10-row first layer
    # is within a factor of two of that, and errors grow (but stay below 100 %) through the net
    assert 0.02 < report.layers["features.0"].relative_error < 0.2
    assert report.relative_error < 1.0
    assert (
        chip.program_weights("head", omniglot.head.weight.detach() + 0.01).devices_programmed
        == 1_120
    )


@pytest.mark.skipif("pcm" not in available_backends(), reason="pcm backend not installed")
def test_output_gains_are_measured_on_the_batch_and_bring_the_chip_nearer_software(
    omniglot, images, tmp_path
):
    from nmhw.deploy.calibration import OUTPUT_GAINS

    fixed = deploy(omniglot, backend="pcm", calibration=images, calibrate_outputs=False, seed=4)
    chip = deploy(omniglot, backend="pcm", calibration=images, seed=4)
    for deployed, expect_default in ((fixed, True), (chip, False)):
        gains = {
            (name, f.index): float(deployed.cores[f.core].output_gain[f.col])
            for name in deployed.layer_names
            for f in deployed.mapping.layer(name).fragments
        }
        assert set(gains.values()) <= set(OUTPUT_GAINS)
        assert (set(gains.values()) == {1.0}) == expect_default
    # each fragment's columns share one gain
    for f in chip.mapping.layer("features.3").fragments:
        g = chip.cores[f.core].output_gain[f.col : f.col + f.cols[1] - f.cols[0]]
        assert bool((g == g[0]).all())
    held_out = torch.rand(25, 1, 28, 28, generator=torch.Generator().manual_seed(9))
    calibrated, default = chip.verify(omniglot, held_out), fixed.verify(omniglot, held_out)
    for name in ("features.3", "features.6", "features.9"):  # each at least 10 % lower
        assert calibrated.layers[name].relative_error < 0.9 * default.layers[name].relative_error
    error = calibrated.relative_error
    # the gains survive re-programming the head and a save/load round trip
    chip.program_weights("head", omniglot.head.weight.detach() + 0.01)
    assert chip.verify(omniglot, held_out).relative_error < 2 * error
    before = [core.output_gain.clone() for core in chip.cores]
    chip.save(tmp_path / "chip.pt")
    loaded = load_chip(tmp_path / "chip.pt", omniglot)
    assert all(torch.equal(a, b.output_gain) for a, b in zip(before, loaded.cores, strict=True))
    for c in (fixed, chip, loaded):
        c.close()


@pytest.mark.skipif("pcm" not in available_backends(), reason="pcm backend not installed")
def test_fragments_sharing_columns_share_one_gain_and_a_failed_measurement_is_undone(monkeypatch):
    model = nn.Sequential(nn.Linear(100, 50, bias=False), nn.ReLU(), nn.Linear(50, 40, bias=False))
    x = torch.rand(64, 100, generator=torch.Generator().manual_seed(2))
    chip = deploy(model, backend="pcm", cores=1, calibration=x)
    a, b = (chip.mapping.layer(n).fragments[0] for n in ("0", "2"))
    assert a.col == b.col  # stacked in one column stripe of the core
    gains = chip.cores[0].output_gain
    shared = gains[b.col : b.col + b.n_cols]
    assert bool((shared == shared[0]).all()) and bool(
        (gains[a.col : a.col + a.n_cols] == shared[0]).all()
    )
    calls = {"n": 0}
    real = type(chip.cores[0]).matvec_at_gains

    def failing(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            raise RuntimeError("the link went down")
        return real(self, *args, **kwargs)

    monkeypatch.setattr(type(chip.cores[0]), "matvec_at_gains", failing)
    with pytest.raises(RuntimeError, match="link went down"):
        chip.calibrate_output_gains(x)
    assert torch.equal(chip.cores[0].output_gain, gains)
    chip.close()


def test_cores_with_exact_outputs_skip_the_output_calibration(omniglot, images):
    with_gains = deploy(omniglot, backend="ideal", calibration=images)
    without = deploy(omniglot, backend="ideal", calibration=images, calibrate_outputs=False)
    assert with_gains.calibrate_output_gains(images) == {}
    assert with_gains.stats()["mvms"] == without.stats()["mvms"] == 0
    assert all(bool((core.output_gain == 1).all()) for core in with_gains.cores)


@pytest.fixture
def closing(monkeypatch):
    """Deployments whose cores and executors record ``close()`` (as remote cores must be closed)."""
    from nmhw.deploy import pipeline
    from nmhw.deploy.runtime import Executor

    closed: list[object] = []
    ideal = available_backends()["ideal"].core_class

    class ClosingCore(ideal):
        def close(self) -> None:
            closed.append(self)

    class ClosingExecutor(Executor):
        def close(self) -> None:
            closed.append(self)
            super().close()

    monkeypatch.setattr(pipeline, "create_core", lambda _name, seed=None: ClosingCore(seed=seed))
    monkeypatch.setattr(pipeline, "Executor", ClosingExecutor)
    return closed


def test_a_failed_calibration_closes_the_cores_and_the_executor(closing):
    with pytest.raises(ConfigError, match="calibration batch"):  # inputs of the wrong width
        deploy(nn.Linear(300, 10), backend="ideal", cores=2, calibration=torch.rand(3, 5))
    names = sorted(type(c).__name__ for c in closing)
    assert names == ["ClosingCore", "ClosingCore", "ClosingExecutor"]


def test_a_failed_mapping_closes_the_cores(closing):
    from nmhw.deploy import MappingError

    with pytest.raises(MappingError):
        deploy(nn.Linear(600, 200), backend="ideal", cores=2)
    assert [type(c).__name__ for c in closing] == ["ClosingCore", "ClosingCore"]


def test_closing_a_chip_closes_its_cores(closing):
    chip = deploy(nn.Linear(300, 10), backend="ideal", cores=2)
    assert closing == []
    chip.close()
    assert closing[1:] == chip.cores and type(closing[0]).__name__ == "ClosingExecutor"


def test_a_failed_load_closes_the_cores(closing, tmp_path):
    chip = deploy(nn.Linear(300, 10), backend="ideal", cores=2)
    chip.save(tmp_path / "chip.pt")
    closing.clear()
    with pytest.raises(StateError, match="do not match the saved mapping"):
        load_chip(tmp_path / "chip.pt", model=nn.Linear(300, 20))
    assert [type(c).__name__ for c in closing] == ["ClosingCore", "ClosingCore"]


@pytest.mark.skipif("pcm" not in available_backends(), reason="pcm backend not installed")
def test_deploy_runs_the_calibration_batch_through_software_once_and_reports_its_phases(
    omniglot, images, monkeypatch
):
    from nmhw.deploy.runtime import HardwareMVM

    passes = []
    on_host = HardwareMVM._on_host

    def counting(self, inputs):
        if self.layer.name == "features.0":
            passes.append(self.mode)
        return on_host(self, inputs)

    monkeypatch.setattr(HardwareMVM, "_on_host", counting)
    events = []
    chip = deploy(omniglot, backend="pcm", calibration=images, on_progress=events.append)
    chip.close()
    # the input ranges and the inputs the output gains are measured on come from one pass
    assert passes == ["calibrate"]
    program = [e for e in events if e.phase == "program"]
    gains = [e for e in events if e.phase == "output_gains"]
    assert events == program + gains  # programming first, then the output gains
    assert program[0] == ("program", 0, 85_680, "cells", None, False)
    assert [e.layer for e in program[1:-1] if e.done == 0][0] == "features.0"
    assert program[-1] == ("program", 85_680, 85_680, "cells", None, True)
    assert [e.done for e in program] == sorted(e.done for e in program)
    assert gains[0] == ("output_gains", 0, None, "column groups", None, False)
    assert gains[-1].finished and gains[-1].done == gains[-1].total == 8


@pytest.mark.skipif("pcm" not in available_backends(), reason="pcm backend not installed")
def test_the_two_round_gain_search_is_as_good_as_trying_every_gain_on_every_input(
    omniglot, monkeypatch
):
    from nmhw.deploy import calibration

    x = torch.rand(64, 1, 28, 28, generator=torch.Generator().manual_seed(3))
    held_out = torch.rand(25, 1, 28, 28, generator=torch.Generator().manual_seed(9))
    searched = deploy(omniglot, backend="pcm", calibration=x, seed=5)
    monkeypatch.setattr(calibration, "SCREEN_VECTORS", calibration.OUTPUT_CALIBRATION_VECTORS)
    exhaustive = deploy(omniglot, backend="pcm", calibration=x, seed=5)
    errors = [c.verify(omniglot, held_out).relative_error for c in (searched, exhaustive)]
    assert errors[0] < 1.05 * errors[1]
    for c in (searched, exhaustive):
        c.close()
