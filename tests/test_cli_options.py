"""One syntax for backend options on every command line."""

import pytest

from l2l.cli import main as l2l_main
from nmhw.cli import main as nmhw_main
from nmhw.cli.options import backend_options, backend_spec, format_backend_spec
from nmhw.errors import ConfigError


def test_values_are_json_when_they_parse():
    assert backend_options(["preset=pcmlike", "adc_headroom=2", "x=1e-3", "flag=true"]) == {
        "preset": "pcmlike", "adc_headroom": 2, "x": 1e-3, "flag": True,
    }


def test_spec_round_trips_through_its_label():
    name, config = backend_spec("pcm:preset=pcmlike,adc_headroom=2.5")
    assert (name, config) == ("pcm", {"preset": "pcmlike", "adc_headroom": 2.5})
    assert backend_spec(format_backend_spec(name, config)) == (name, config)
    assert backend_spec("ideal") == ("ideal", {})


@pytest.mark.parametrize("bad", [":preset=x", "pcm:preset", "pcm:=3", "pcm:preset=a,,b=2"])
def test_malformed_specs_say_how_to_write_them(bad):
    with pytest.raises(ConfigError, match="KEY=VALUE"):
        backend_spec(bad)


@pytest.mark.parametrize(
    ("prog", "argv", "needles"),
    [
        ("nmhw", ["deploy", "--model", "l2l.models:omniglot_cnn", "--input-shape", "1,28,28",
                  "--backend", "pcm:bogus=1"], ["bogus=1", "not an option (allowed: adc_headroom"]),
        ("nmhw", ["deploy", "--model", "l2l.models:omniglot_cnn", "--input-shape", "1,28,28",
                  "--backend", "quantized:weight_bits=99"],
         ["weight_bits=99", "less than or equal to 16"]),
        ("nmhw", ["serve", "--port", "0", "--backend", "ideal:rows=0"], ["rows=0", "greater than"]),
        ("l2l", ["eprop", "train", "--checkpoint-every-s", "0", "--run-dir", "{tmp}"],
         ["checkpoint_every_s=0.0", "greater than 0"]),
    ],
    ids=["unknown-option", "out-of-range", "serve", "train-config"],
)
def test_invalid_options_are_one_line_naming_field_value_and_what_is_allowed(prog, argv, needles,
                                                                            capsys, tmp_path):
    """Before: pydantic's 4-line message, with a URL."""
    main = nmhw_main if prog == "nmhw" else l2l_main
    assert main([a.replace("{tmp}", str(tmp_path / "run")) for a in argv]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "pydantic.dev" not in err, err
    for needle in needles:
        assert needle in err
