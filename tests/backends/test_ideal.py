import torch

import nmhw


def test_matvec_equals_x_at_w_to_float_precision():
    core = nmhw.create_core("ideal")
    g = torch.Generator().manual_seed(0)
    w = torch.rand(256, 256, generator=g) * 2 - 1
    x = torch.rand(100, 256, generator=g) * 2 - 1
    core.program(w)
    torch.testing.assert_close(core.matvec(x), x @ w, rtol=0, atol=0)
    assert torch.equal(core.read(), w)
    region = core.matvec(x[:, 10:50], rows=(10, 50), cols=(3, 9))
    torch.testing.assert_close(region, x[:, 10:50] @ w[10:50, 3:9], rtol=0, atol=0)


def test_describes_an_exact_time_invariant_core():
    d = nmhw.create_core("ideal").describe()
    assert (d.rows, d.cols, d.weight_bits, d.input_bits, d.output_bits, d.drifts) == (
        256,
        256,
        None,
        None,
        None,
        False,
    )
