import itertools

import pytest

from nmhw.core import CoreDescription
from nmhw.deploy import MappingError, plan_mapping
from nmhw.deploy.mapping import cores_needed, split_sizes

CORE = CoreDescription(
    backend="any",
    rows=256,
    cols=256,
    weight_bits=None,
    input_bits=None,
    output_bits=None,
    drifts=False,
)
OMNIGLOT = [
    ("features.0", 10, 56),
    ("features.3", 505, 56),
    ("features.6", 505, 56),
    ("features.9", 505, 56),
    ("head", 56, 5),
]


def assert_valid(mapping, shapes):
    by_core = {}
    for (name, rows, cols), plan in zip(shapes, mapping.layers, strict=True):
        assert (plan.name, plan.rows, plan.cols) == (name, rows, cols)
        covered = set()
        for f in plan.fragments:
            core = mapping.cores[f.core]
            assert f.row + f.n_rows <= core.rows and f.col + f.n_cols <= core.cols
            assert f.n_rows <= core.rows and f.n_cols <= core.cols
            cells = set(itertools.product(range(*f.rows), range(*f.cols)))
            assert not covered & cells
            covered |= cells
            by_core.setdefault(f.core, []).append(f)
        assert len(covered) == rows * cols  # every weight placed exactly once
    for frags in by_core.values():  # regions on one core never overlap
        for a, b in itertools.combinations(frags, 2):
            assert (
                a.row + a.n_rows <= b.row
                or b.row + b.n_rows <= a.row
                or a.col + a.n_cols <= b.col
                or b.col + b.n_cols <= a.col
            )


def test_split_sizes_are_balanced():
    assert split_sizes(505, 256) == [253, 252]
    assert split_sizes(256, 256) == [256]
    assert split_sizes(1000, 256) == [250, 250, 250, 250]
    assert split_sizes(257, 256) == [129, 128]


def test_omniglot_cnn_fits_two_cores_with_each_big_conv_split_across_both():
    mapping = plan_mapping(OMNIGLOT, [CORE, CORE])
    assert_valid(mapping, OMNIGLOT)
    assert mapping.cores_used == 2
    assert mapping.cells_total == 85_680
    assert mapping.devices_total == 342_720
    for name in ("features.3", "features.6", "features.9"):
        plan = mapping.layer(name)
        assert [f.n_rows for f in plan.fragments] == [253, 252]
        assert plan.cores == (0, 1)
    assert len(mapping.layer("head").fragments) == 1


def test_is_a_pure_function_of_shapes_and_descriptions():
    assert plan_mapping(OMNIGLOT, [CORE, CORE]) == plan_mapping(OMNIGLOT, [CORE, CORE])


@pytest.mark.parametrize(
    "shapes",
    [
        [("a", 1000, 700)],
        [("a", 300, 40), ("b", 40, 300), ("c", 7, 7), ("d", 256, 256)],
        [(f"l{i}", 30 + 17 * i, 20 + 11 * i) for i in range(12)],
    ],
)
def test_placements_are_complete_and_disjoint(shapes):
    n = cores_needed(shapes, CORE)
    mapping = plan_mapping(shapes, [CORE] * n)
    assert_valid(mapping, shapes)
    if n > 1:
        with pytest.raises(MappingError):
            plan_mapping(shapes, [CORE] * (n - 1))


@pytest.mark.parametrize("side", [48, 64, 100, 256])
def test_the_bisected_core_count_is_the_fewest_that_fit(side):
    """The count is bisected; here it is checked against trying one core count after another."""
    core = CORE.model_copy(update={"rows": side, "cols": side})
    shapes = [("a", 300, 70), ("b", 70, 300), ("c", 9, 9), ("d", 256, 200)]
    fewest = next(n for n in itertools.count(1) if _fits(shapes, [core] * n))
    assert fewest > 1
    assert cores_needed(shapes, core) == fewest


def _fits(shapes, cores):
    try:
        plan_mapping(shapes, cores)
    except MappingError:
        return False
    return True


def test_too_large_says_how_many_cores():
    with pytest.raises(MappingError, match=r"needs 2 cores: deploy with cores=2") as raised:
        plan_mapping(OMNIGLOT, [CORE])
    assert raised.value.fix == ("cores", 2)  # for a front end to name its own spelling
    big = [("a", 1024, 1024)]
    with pytest.raises(MappingError, match=r"needs 16 cores"):
        plan_mapping(big, [CORE] * 4)


def test_small_cores_fragment_columns_too():
    small = CORE.model_copy(update={"rows": 64, "cols": 32})
    shapes = [("a", 100, 50)]
    mapping = plan_mapping(shapes, [small] * 4)
    assert_valid(mapping, shapes)
    assert [f.index for f in mapping.layer("a").fragments] == [(0, 0), (0, 1), (1, 0), (1, 1)]
    assert mapping.layer("a").cores == (0, 1, 2, 3)
