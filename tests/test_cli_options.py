"""One syntax for backend options on every command line."""

import pytest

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
