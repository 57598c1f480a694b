"""Behaviour of the ``pcm`` backend: published statistics, drift and its correction, I/O, cost."""

import itertools
import math
from typing import ClassVar

import pytest
import torch

import nmhw
from backends.pcm import PRESETS
from backends.pcm.cost import mvm_time_s
from nmhw.core import OUTPUT_GAIN_RANGE
from nmhw.errors import CoreInputError, StateError
from nmhw.metrics import relative_error
from nmhw.testing import CoreConformance, same_state

PRESET_NAMES = sorted(PRESETS)
DAY_S = 86400.0


def uniform(shape, seed):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(shape, generator=g) * 2 - 1


class TestConformancePCMLike(CoreConformance):
    backend = "pcm"
    core_config: ClassVar[dict] = {"preset": "pcmlike"}


class TestConformanceOnePhaseDynamic(CoreConformance):
    backend = "pcm"
    core_config: ClassVar[dict] = {
        "mvm_phases": 1,
        "input_scaling": "dynamic",
        "one_phase_asymmetry": 0.02,
    }


def test_describes_an_8bit_4bit_drifting_core():
    d = nmhw.create_core("pcm", seed=0).describe()
    assert (d.weight_bits, d.input_bits, d.output_bits, d.drifts) == (4, 8, 8, True)


@pytest.mark.parametrize("preset", PRESET_NAMES)
@pytest.mark.parametrize("with_read_noise", [False, True])
def test_read_error_has_the_published_spread(preset, with_read_noise):
    """read() − target, binned by target, has the variance the fit predicts: σ_prog(x)² (plus,
    with read noise, the 1/f variance at the first read t0). Each bin holds n ≈ 7,000 cells, so
    the sample variance has relative s.e. √(2/n) ≈ 1.7 %; we allow 4 s.e. plus 3 % for the
    verify window's residual (≤ tol²/3 of a variance ≥ 0.0069 µS² per device)."""
    core = nmhw.create_core("pcm", seed=3, preset=preset, read_noise_scale=float(with_read_noise))
    w = uniform(core.shape, seed=4)
    core.program(w)
    p = PRESETS[preset]
    scale = w.abs().amax(dim=0, keepdim=True)
    x = (w.abs() / scale).flatten()
    err_uS = ((core.read() - w) / scale * p.g_max_uS).flatten()
    expected = p.prog_sigma_uS(x).square()
    if with_read_noise:
        growth = math.log((p.t0_s + p.t_read_s) / (2 * p.t_read_s))
        expected = expected + (p.read_q(x) * x * p.g_max_uS).square() * growth
    edges = torch.linspace(0.1, 1.0, 9)
    for lo, hi in itertools.pairwise(edges):
        sel = (x >= lo) & (x < hi)
        n = int(sel.sum())
        measured, predicted = float(err_uS[sel].square().mean()), float(expected[sel].mean())
        assert abs(measured / predicted - 1) < 4 * math.sqrt(2 / n) + 0.03, (
            float(lo),
            measured,
            predicted,
        )


@pytest.mark.parametrize("preset", PRESET_NAMES)
def test_mvm_error_fresh_after_a_day_and_corrected(preset):
    """Fresh error in the band real chips show; a day of drift shrinks the outputs; the column
    correction recovers most of it (what remains: ν spread and grown read noise)."""
    core = nmhw.create_core("pcm", seed=0, preset=preset)
    w, x = uniform(core.shape, 1), uniform((256, 256), 2)
    core.program(w)
    ideal = x @ w
    fresh = relative_error(core.matvec(x), ideal)
    core.advance_time(DAY_S)
    drifted = core.matvec(x)
    day = relative_error(drifted, ideal)
    shrink = float((drifted * ideal).sum() / ideal.square().sum())
    core.drift_correct()
    corrected = relative_error(core.matvec(x), ideal)
    assert 0.03 < fresh < 0.11
    assert day > 2 * fresh and shrink < 0.9
    assert corrected - fresh < 0.5 * (day - fresh)  # most of the drift error is recovered


YEAR_S = 365 * DAY_S


def test_aging_changes_the_outputs_and_the_correction_brings_them_back_toward_fresh():
    """A year of drift: the outputs change and their error grows several-fold; drift_correct()
    brings the error back to within half of what drift added."""
    core = nmhw.create_core("pcm", seed=0)
    w, x = uniform(core.shape, 1), uniform((256, 256), 2)
    core.program(w)
    fresh_y = core.matvec(x)
    fresh = relative_error(fresh_y, x @ w)
    core.advance_time(YEAR_S)
    aged_y = core.matvec(x)
    aged = relative_error(aged_y, x @ w)
    core.drift_correct()
    corrected = relative_error(core.matvec(x), x @ w)
    assert relative_error(aged_y, fresh_y) > 0.3
    assert aged > 3 * fresh
    assert corrected - fresh < 0.5 * (aged - fresh)


def test_reprogrammed_columns_of_an_aged_corrected_core_read_as_fresh_ones():
    """Columns re-programmed whole on a core corrected after a year: they hold only fresh cells
    and read with a fresh core's error (not with a year's correction, ≈ 2×, applied to fresh
    devices); the columns not written keep their correction."""
    core = nmhw.create_core("pcm", seed=0)
    w, x = uniform(core.shape, 1), uniform((256, 256), 2)
    core.program(w)
    fresh = relative_error(core.matvec(x), x @ w)
    core.advance_time(YEAR_S)
    core.drift_correct()
    kept_gain = core.col_gain[128:].clone()
    assert float(core.col_gain.mean()) > 1.5  # what a year's correction multiplies by
    w2 = uniform((256, 128), 3)
    core.program(w2)
    rewritten = relative_error(core.matvec(x)[:, :128], x @ w2)
    assert rewritten < 1.2 * fresh
    assert torch.equal(core.col_gain[128:], kept_gain)
    assert core.stats["calibration_mvms"] == 256  # the drift_correct() only


def test_fresh_cells_beside_aged_ones_fit_the_columns_correction():
    """Half of each of 128 columns re-programmed after a year of drift and its correction: the
    fresh cells are programmed to the level the aged ones have drifted to, so the column's one
    correction fits both and the columns read about as well as the columns left aged."""
    core = nmhw.create_core("pcm", seed=0)
    w, x = uniform(core.shape, 1), uniform((256, 256), 2)
    core.program(w)
    core.advance_time(YEAR_S)
    core.drift_correct()
    aged = relative_error(core.matvec(x)[:, 128:], x @ w[:, 128:])
    w2 = w.clone()
    w2[:128, :128] = uniform((128, 128), 3)
    core.program(w2[:128, :128])
    mixed = relative_error(core.matvec(x)[:, :128], x @ w2[:, :128])
    assert mixed < 1.1 * aged


def test_programming_leaves_a_core_never_corrected_uncorrected():
    core = nmhw.create_core("pcm", seed=0)
    core.program(uniform(core.shape, 1))
    core.advance_time(DAY_S)
    core.program(uniform((256, 16), 2))
    assert bool((core.col_gain == 1).all()) and bool((core.col_offset == 0).all())
    assert core.stats.get("calibration_mvms", 0) == 0


@pytest.mark.parametrize("draws", ["table", "fresh"])
def test_read_noise_is_fresh_on_every_mvm(draws):
    """Repeating one MVM on the same devices: the outputs scatter with the same variance whether
    the normals come from the noise table or from new draws, and the scatter is uncorrelated
    from one MVM to the next and between neighbouring columns (n ≈ 100,000 pairs: s.e. 0.003)."""
    w, x = uniform((256, 256), 1), uniform((4, 256), 2)
    spread = {}
    for mode in ("fresh", draws):
        core = nmhw.create_core("pcm", seed=5, read_noise_draws=mode)
        core.program(w)
        core.advance_time(DAY_S)
        y = torch.stack([core.matvec(x) for _ in range(100)])
        spread[mode] = y - y.mean(0)
    resid = spread[draws]
    ratio = float(resid.square().mean() / spread["fresh"].square().mean())
    assert ratio == pytest.approx(1.0, abs=0.05)

    def corr(a, b):
        return float(torch.corrcoef(torch.stack([a.flatten(), b.flatten()]))[0, 1])

    assert abs(corr(resid[1:], resid[:-1])) < 0.015  # MVM after MVM
    assert abs(corr(resid[..., 1:], resid[..., :-1])) < 0.015  # column next to column


def test_bfloat16_array_products_match_float32():
    """The bfloat16 arithmetic of ``array_dtype`` changes the device model by far less than its
    noise: same devices, same drift, the error against x@W agrees within 0.2 points, with and
    without read noise, at small batches (float32 under "auto") and in chunked large batches."""
    w, x = uniform((256, 256), 1), uniform((3000, 256), 2)
    for read_noise in (0.0, 1.0):
        errors = {}
        for dtype in ("float32", "bfloat16", "auto"):
            core = nmhw.create_core("pcm", seed=0, array_dtype=dtype, read_noise_scale=read_noise)
            core.program(w)
            core.advance_time(DAY_S)
            core.drift_correct()
            errors[dtype] = [relative_error(core.matvec(x[:n]), x[:n] @ w) for n in (8, 3000)]
        for dtype in ("bfloat16", "auto"):
            assert errors[dtype] == pytest.approx(errors["float32"], abs=0.002), (
                read_noise,
                errors,
            )


@pytest.mark.parametrize("input_scaling", ["fixed", "dynamic"])
@pytest.mark.parametrize("array_dtype", ["float32", "bfloat16"])
def test_fused_cpu_kernels_compute_what_the_torch_path_does(input_scaling, array_dtype):
    """The numba DAC/ADC kernels (CPU) and the torch ops (CUDA, 1-phase asymmetry) give the same
    outputs up to float32 rounding order: at most one output in a thousand moves, by one ADC
    code at most (a rounding tie), after drift correction, with and without read noise."""
    w, x = uniform((256, 256), 1), uniform((3000, 256), 2)
    for read_noise in (0.0, 1.0):
        outputs = []
        for fused in (True, False):
            core = nmhw.create_core(
                "pcm",
                seed=0,
                input_scaling=input_scaling,
                array_dtype=array_dtype,
                read_noise_scale=read_noise,
            )
            core._fused = fused
            core.program(w)
            core.advance_time(DAY_S)
            core.drift_correct()
            outputs.append(
                torch.cat([core.matvec(x[:8]), core.matvec(x)]) / core._effective().out_gain
            )
        codes_apart = (outputs[0] - outputs[1]).abs()
        assert float(codes_apart.max()) < 1.001, read_noise
        assert float((codes_apart > 1e-3).float().mean()) < 1e-3, read_noise


def test_fused_dac_rounds_to_bfloat16_as_torch_does():
    """The kernel writes bfloat16 bit patterns itself: codes exact, squares rounded to nearest
    even, the same bits as torch's own conversion."""
    from backends.pcm import kernels

    x = uniform((64, 256), 3) * 1.2  # some beyond the full scale, clipped
    codes, scale = kernels.dac(x, torch.bfloat16, dynamic=False, squares=True)
    q = (x.clamp(-1, 1) * 127).round()
    assert scale is None
    assert torch.equal(codes[0], q.bfloat16())
    assert torch.equal(codes[1], (q * q).bfloat16())


def test_drift_uses_each_devices_own_age():
    core = nmhw.create_core(
        "pcm", seed=0, preset="pcmlike", read_noise_scale=0.0, prog_noise_scale=0.0
    )
    w = uniform((128, 256), 5).abs() + 0.1
    core.program(w, row=0)
    core.advance_time(30 * DAY_S)
    core.program(w, row=128)
    old, new = core.read(rows=(0, 128)), core.read(rows=(128, 256))
    assert float((old / w).mean()) < 0.75  # a month of drift
    assert abs(float((new / w).mean()) - 1) < 0.01  # just programmed


def test_reprogramming_k_cells_touches_only_their_devices():
    core = nmhw.create_core("pcm", seed=0)
    w = uniform((64, 48), 6)
    core.program(w, row=10, col=20)
    core.advance_time(100.0)
    before = {k: v.clone() for k, v in core.state_dict()["tensors"].items()}
    cells = [(0, 0), (5, 7), (33, 40), (63, 47), (12, 3)]
    changed = w.clone()
    for r, c in cells:
        changed[r, c] = -changed[r, c] * 0.5
    report = core.program(changed, row=10, col=20)
    k = len(cells)
    assert report.cells_programmed == k and report.devices_programmed == 4 * k
    assert report.counters["pulses"] >= 4 * k
    after = core.state_dict()["tensors"]
    allowed = torch.zeros(core.shape, dtype=torch.bool)
    for r, c in cells:
        allowed[10 + r, 20 + c] = True
    for name in ("g_prog_uS", "nu", "programmed_at_s"):
        diff = (after[name] != before[name]).any(dim=0)
        assert not bool((diff & ~allowed).any()), name
    touched = after["programmed_at_s"] != before["programmed_at_s"]
    assert int(touched.sum()) == 4 * k  # all four devices of every re-programmed cell
    assert bool((after["g_prog_uS"] != before["g_prog_uS"])[:, allowed].any(dim=0).all())
    assert core.stats["devices_programmed"] == 4 * (64 * 48 + k)


def test_program_and_verify_converges_and_counts_pulses():
    core = nmhw.create_core("pcm", seed=0)
    report = core.program(uniform(core.shape, 7))
    c = report.counters
    assert c["devices_unconverged"] == 0
    devices = 4 * 256 * 256
    assert devices <= c["pulses"] <= devices * 8  # RESETs plus a handful of SET pulses each
    assert c["program_time_s"] > 0 and c["program_energy_J"] > 0
    assert core.stats["pulses"] == c["pulses"]
    tight = nmhw.create_core("pcm", seed=0, max_pulses=1).program(uniform(core.shape, 7))
    assert tight.counters["devices_unconverged"] > 0


def test_dynamic_input_scaling_keeps_small_inputs_precise():
    w, x = uniform((256, 256), 8), 0.01 * uniform((64, 256), 9)
    errors = {}
    for mode in ("fixed", "dynamic"):
        core = nmhw.create_core("pcm", seed=0, input_scaling=mode)
        core.program(w)
        errors[mode] = relative_error(core.matvec(x), x @ w)
    assert errors["dynamic"] < 0.15 < errors["fixed"]


def test_fixed_inputs_clip_at_the_dac_full_scale():
    core = nmhw.create_core("pcm", seed=0, read_noise_scale=0.0, prog_noise_scale=0.0)
    w = uniform((256, 256), 10)
    core.program(w)
    x = uniform((32, 256), 11)
    assert relative_error(core.matvec(3 * x), (3 * x).clamp(-1, 1) @ w) < 0.03


def test_output_gain_narrows_the_adc_range_finer_steps_earlier_clipping():
    core = nmhw.create_core(
        "pcm", seed=0, read_noise_scale=0.0, prog_noise_scale=0.0, drift_scale=0.0
    )
    w = torch.full((256, 2), 0.1)
    core.program(w, col=0)
    full_scale = core.config.adc_headroom * float(torch.linalg.vector_norm(w[:, 0]))  # 6.4
    x = torch.zeros(64, 256)
    x[:, :16] = torch.linspace(-1, 1, 64)[:, None]  # outputs up to 1.6 = full scale / 4
    exact = x @ w
    errors, peaks = {}, {}
    for gain in (1.0, 2.0, 8.0):
        core.set_output_gain(gain, cols=(0, 2))
        y = core.matvec(x, cols=(0, 2))
        errors[gain], peaks[gain] = float((y - exact).abs().max()), float(y.abs().max())
    assert errors[2.0] < 0.6 * errors[1.0] < 0.06  # half the ADC step
    assert peaks[8.0] == pytest.approx(full_scale / 8, rel=0.02)  # clipped
    assert peaks[2.0] == pytest.approx(1.6, rel=0.02)


def test_drift_correction_is_fitted_at_the_adcs_own_range_whatever_the_gain():
    """Its random calibration inputs would clip in a narrowed range; the fit must not suffer."""
    w, x = uniform((256, 256), 12), (uniform((64, 256), 13) > 0.94).float()  # sparse inputs
    core = nmhw.create_core("pcm", seed=0)
    core.program(w)
    core.set_output_gain(8.0)
    before = relative_error(core.matvec(x), x @ w)
    core.drift_correct()
    assert relative_error(core.matvec(x), x @ w) < 1.2 * before
    assert torch.equal(core.output_gain, torch.full((256,), 8.0))


def test_one_phase_asymmetry_costs_precision_four_phase_does_not_see_it():
    w, x = uniform((256, 256), 12), uniform((128, 256), 13)
    errors = {}
    for phases in (1, 4):
        core = nmhw.create_core("pcm", seed=0, mvm_phases=phases, one_phase_asymmetry=0.1)
        core.program(w)
        errors[phases] = relative_error(core.matvec(x), x @ w)
    assert errors[1] > errors[4] + 0.02


def test_cost_counters_follow_the_mode():
    for phases, per_mvm in ((4, 521e-9), (1, 133e-9)):
        core = nmhw.create_core("pcm", seed=0, mvm_phases=phases)
        core.program(uniform((256, 256), 14))
        core.matvec(torch.zeros(10, 256))
        assert core.stats["mvm_time_s"] == pytest.approx(10 * per_mvm, rel=0.01)
        assert mvm_time_s(phases) == pytest.approx(per_mvm, rel=0.01)
    e4 = nmhw.create_core("pcm", seed=0, mvm_phases=4)
    e4.matvec(torch.zeros(1, 256))
    e1 = nmhw.create_core("pcm", seed=0, mvm_phases=1)
    e1.matvec(torch.zeros(1, 256))
    assert e4.stats["mvm_energy_J"] / e1.stats["mvm_energy_J"] == pytest.approx(9.76 / 2.48)


def test_drift_correct_counts_calibration_mvms():
    core = nmhw.create_core("pcm", seed=0, calibration_vectors=64)
    core.program(uniform((256, 256), 15))
    core.drift_correct()
    assert core.stats["calibration_mvms"] == 64 and core.stats["mvms"] == 0


def test_bad_config_is_refused():
    with pytest.raises(nmhw.ConfigError):
        nmhw.create_core("pcm", preset="nope")
    with pytest.raises(nmhw.ConfigError):
        nmhw.create_core("pcm", adc_headroom=0)


@pytest.mark.parametrize(
    "fused", [True, False], ids=["one product for all gains", "a matvec per gain"]
)
def test_matvec_at_gains_is_matvec_at_each_gain_and_keeps_the_gains(fused, monkeypatch):
    """The results match a matvec at each gain (error against the exact product alike), the
    columns keep their gains, and a failure midway leaves them as they were."""
    options = {} if fused else {"mvm_phases": 1, "one_phase_asymmetry": 0.01}  # the torch path
    g = torch.Generator().manual_seed(0)
    w, x = torch.randn(256, 256, generator=g) * 0.3, torch.rand(512, 256, generator=g) * 0.2
    a, b = (nmhw.create_core("pcm", seed=5, **options) for _ in range(2))
    for core in (a, b):
        core.program(w)
        core.set_output_gain(2.0, cols=(0, 128))
    gains, region = [0.5, 1.0, 4.0, 8.0], {"rows": (0, 256), "cols": (0, 200)}
    before = a.output_gain
    mvms = a.stats["mvms"]
    together = a.matvec_at_gains(x, gains, **region)
    assert torch.equal(a.output_gain, before) and a.stats["mvms"] - mvms == 4 * 512
    exact = x @ w[:, :200]
    for gain, y in zip(gains, together, strict=True):
        b.set_output_gain(gain, cols=(0, 200))
        alone = b.matvec(x, **region)
        assert y.shape == alone.shape
        e_together, e_alone = relative_error(y, exact), relative_error(alone, exact)
        assert abs(e_together - e_alone) < 0.1 * e_alone + 1e-3
    if not fused:
        calls = {"n": 0}
        matvec = type(a).matvec

        def failing(self, *args, **kwargs):
            calls["n"] += 1
            if calls["n"] == 2:
                raise RuntimeError("the link went down")
            return matvec(self, *args, **kwargs)

        monkeypatch.setattr(type(a), "matvec", failing)
        with pytest.raises(RuntimeError, match="link went down"):
            a.matvec_at_gains(x, gains, **region)
        assert torch.equal(a.output_gain, before)


def test_matvec_at_gains_draws_what_matvecs_at_each_gain_draw():
    """Two cores of one seed: one call for all gains, or a matvec per gain; the same noise
    draws, so the results agree but for float rounding, and the cores stay in step."""
    g = torch.Generator().manual_seed(1)
    w, x = torch.randn(256, 256, generator=g) * 0.3, torch.rand(2500, 256, generator=g) * 0.2
    a, b = (nmhw.create_core("pcm", seed=8) for _ in range(2))
    for core in (a, b):
        core.program(w)
    gains = [1.0, 3.0, 0.75]
    together = a.matvec_at_gains(x, gains)
    alone = []
    for gain in gains:
        b.set_output_gain(gain)
        alone.append(b.matvec(x))
    b.set_output_gain(1.0)
    for y, z in zip(
        together, alone, strict=True
    ):  # float rounding of the scales; rarely one ADC step
        close = (y - z).abs() <= 1e-5 * z.abs() + 1e-7
        assert close.float().mean() > 0.999
    assert torch.equal(a.matvec(x[:5]), b.matvec(x[:5]))  # the generators stayed in step


def test_when_every_device_drifts_alike_the_correction_undoes_a_year():
    """``nu_state_x`` and ``nu_spread_scale=0``: every device drifts with one exponent, so after
    a year the column correction brings the MVM error nearly back to the fresh one; with the
    published state dependence and spread, most of the year's error stays."""
    w, x = uniform((256, 256), 1), uniform((256, 256), 2)
    added = {}
    for name, options in (
        ("published", {}),
        ("alike", {"nu_state_x": 0.5, "nu_spread_scale": 0.0}),
    ):
        core = nmhw.create_core("pcm", seed=0, **options)
        core.program(w)
        fresh = relative_error(core.matvec(x), x @ w)
        core.advance_time(YEAR_S)
        core.drift_correct()
        added[name] = relative_error(core.matvec(x), x @ w) - fresh
    assert added["alike"] < 0.3 * added["published"]


@pytest.mark.parametrize("gain", [1e-45, 1e-7, 2e6, 3e38])
def test_output_gains_outside_their_range_are_refused_and_its_ends_compute(gain):
    """Before: 1e-45 and 3e38 were taken, and the matvecs after them were NaN."""
    core = nmhw.create_core("pcm", seed=0, rows=8, cols=8)
    core.program(torch.full((8, 8), 0.5))
    with pytest.raises(CoreInputError, match=r"from 1e-06 to 1e\+06"):
        core.set_output_gain(gain)
    for allowed in OUTPUT_GAIN_RANGE:
        core.set_output_gain(allowed)
        assert bool(core.matvec(torch.full((8,), 0.5)).isfinite().all())
        core.drift_correct()
        assert bool(core.matvec(torch.full((8,), 0.5)).isfinite().all())


@pytest.mark.parametrize(
    ("name", "value", "match"),
    [
        ("g_prog_uS", float("inf"), "holds NaN or infinite"),
        ("g_prog_uS", -1.0, "'g_prog_uS' must hold values >= 0"),
        ("nu", float("nan"), "holds NaN or infinite"),
        ("nu", -0.1, "'nu' must hold values >= 0"),
        ("programmed_at_s", 1e9, "'programmed_at_s' must hold values in \\[0, time_s\\]"),
        ("w_scale", 0.0, "'w_scale' must hold values > 0"),
        ("col_gain", 0.0, "'col_gain' must hold values > 0"),
        ("col_offset", float("-inf"), "holds NaN or infinite"),
    ],
)
def test_a_state_holding_device_values_no_core_makes_is_refused(name, value, match):
    """Before: an infinite conductance loaded, and every matvec after it was NaN."""
    source = nmhw.create_core("pcm", seed=0, rows=8, cols=8)
    source.program(torch.full((8, 8), 0.5))
    source.advance_time(60.0)
    state = source.state_dict()
    state["tensors"][name] = torch.full_like(state["tensors"][name], value)
    core = nmhw.create_core("pcm", seed=1, rows=8, cols=8)
    before = core.state_dict()
    with pytest.raises(StateError, match=match):
        core.load_state_dict(state)
    assert same_state(core.state_dict(), before)
    core.load_state_dict(source.state_dict())  # the state as the core made it loads
