"""One syntax for backend options on every command line."""

import pytest

from l2l.cli import main as l2l_main
from nmhw.cli import main as nmhw_main
from nmhw.errors import ConfigError
from nmhw.registry import BackendSpec, parse_backend_options


def test_values_are_json_when_they_parse():
    assert parse_backend_options(["preset=pcmlike", "adc_headroom=2", "x=1e-3", "flag=true"]) == {
        "preset": "pcmlike",
        "adc_headroom": 2,
        "x": 1e-3,
        "flag": True,
    }


def test_spec_round_trips_through_its_label():
    name, config = BackendSpec.parse("pcm:preset=pcmlike,adc_headroom=2.5")
    assert (name, config) == ("pcm", {"preset": "pcmlike", "adc_headroom": 2.5})
    assert BackendSpec.parse(str(BackendSpec(name, config))) == (name, config)
    assert BackendSpec.parse("ideal") == ("ideal", {})


@pytest.mark.parametrize("bad", [":preset=x", "pcm:preset", "pcm:=3", "pcm:preset=a,,b=2"])
def test_malformed_specs_say_how_to_write_them(bad):
    with pytest.raises(ConfigError, match="KEY=VALUE"):
        BackendSpec.parse(bad)


COMMANDS_WITH_ONE_BACKEND = [
    ("nmhw", ["deploy", "--backend", "quantized"]),
    ("nmhw", ["serve", "--backend", "quantized"]),
    ("l2l", ["maml", "evaluate", "--backend", "quantized"]),
    ("l2l", ["eprop", "evaluate", "--backend", "quantized"]),
]


def _parser(prog):
    if prog == "nmhw":
        from nmhw.cli import build_parser
    else:
        from l2l.cli import build_parser
    return build_parser()


def _command(argv):
    return " ".join(argv) if isinstance(argv, list) else argv


@pytest.mark.parametrize("prog,argv", COMMANDS_WITH_ONE_BACKEND, ids=_command)
def test_backend_option_is_the_spelling_and_backend_config_its_alias(prog, argv):
    from nmhw.cli.options import backend_config

    parser = _parser(prog)
    spelled = parser.parse_args(
        [*argv, "--backend-option", "weight_bits=4", "--backend-option", "x=a"]
    )
    alias = parser.parse_args([*argv, "--backend-config", '{"weight_bits": 4, "x": "a"}'])
    assert backend_config(spelled, {}) == backend_config(alias, {}) == {"weight_bits": 4, "x": "a"}
    both = parser.parse_args(
        [*argv, "--backend-config", '{"weight_bits": 4}', "--backend-option", "weight_bits=2"]
    )
    # the spec's options first, then the JSON, then the pairs: the last word wins
    assert backend_config(both, {"seed_like": 1}) == {"seed_like": 1, "weight_bits": 2}
    command = parser._subparsers._group_actions[0].choices[argv[0]]
    if prog == "l2l":
        command = command._subparsers._group_actions[0].choices[argv[1]]
    help_text = command.format_help()
    assert "--backend-option KEY=VALUE" in help_text and "alias" in help_text


@pytest.mark.parametrize("text,message", [("{", "not JSON"), ("[1]", "JSON object")])
def test_a_bad_backend_config_is_one_clear_error(text, message):
    from nmhw.cli.options import backend_config

    args = _parser("nmhw").parse_args(["deploy", "--backend", "ideal", "--backend-config", text])
    with pytest.raises(ConfigError, match=message):
        backend_config(args, {})


def test_maml_help_summary_names_every_subcommand(capsys):
    with pytest.raises(SystemExit):
        _parser("l2l").parse_args(["maml", "--help"])
    summary = capsys.readouterr().out.split("positional arguments")[0]
    for command in ("train", "evaluate", "info", "report"):
        assert command in summary


def test_backend_lists_default_to_every_local_backend_and_keep_their_options():
    import argparse

    from nmhw.cli.options import add_backend_list, backend_list
    from nmhw.registry import available_backends, local_backends

    parser = argparse.ArgumentParser()
    add_backend_list(parser)
    assert "remote" in available_backends() and "remote" not in local_backends()
    assert backend_list(parser.parse_args([])) == [(name, {}) for name in local_backends()]
    assert " ".join(local_backends()) in parser.format_help().replace("\n", " ").replace("  ", " ")
    given = parser.parse_args(["--backend", "pcm:preset=pcmlike", "--backend", "ideal"])
    assert backend_list(given) == [("pcm", {"preset": "pcmlike"}), ("ideal", {})]


def test_a_remote_backend_is_labelled_by_the_hosted_backend_and_host():
    config = {"url": "tcp://127.0.0.1:5555", "token_file": "/home/me/secret-token"}
    assert BackendSpec("remote", config).label("pcm") == "pcm @ 127.0.0.1:5555"
    assert BackendSpec("pcm", {"preset": "pcmlike"}).label("pcm") == "pcm:preset=pcmlike"
    assert BackendSpec("ideal", {}).label() == "ideal"


@pytest.mark.parametrize(
    ("prog", "argv", "needles"),
    [
        (
            "nmhw",
            [
                "deploy",
                "--model",
                "l2l.models:omniglot_cnn",
                "--input-shape",
                "1,28,28",
                "--backend",
                "pcm:bogus=1",
            ],
            ["bogus=1", "not an option (allowed: adc_headroom"],
        ),
        (
            "nmhw",
            [
                "deploy",
                "--model",
                "l2l.models:omniglot_cnn",
                "--input-shape",
                "1,28,28",
                "--backend",
                "quantized:weight_bits=99",
            ],
            ["weight_bits=99", "less than or equal to 16"],
        ),
        ("nmhw", ["serve", "--port", "0", "--backend", "ideal:rows=0"], ["rows=0", "greater than"]),
        (
            "l2l",
            ["eprop", "train", "--checkpoint-every-s", "0", "--run-dir", "{tmp}"],
            ["checkpoint_every_s=0.0", "greater than 0"],
        ),
    ],
    ids=["unknown-option", "out-of-range", "serve", "train-config"],
)
def test_invalid_options_are_one_line_naming_field_value_and_what_is_allowed(
    prog, argv, needles, capsys, tmp_path
):
    """Before: pydantic's 4-line message, with a URL."""
    main = nmhw_main if prog == "nmhw" else l2l_main
    assert main([a.replace("{tmp}", str(tmp_path / "run")) for a in argv]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "pydantic.dev" not in err, err
    for needle in needles:
        assert needle in err


def test_integer_options_are_checked_by_argparse_in_one_line():
    import argparse
    import re

    from nmhw.cli.numbers import SEED, count, integer

    assert count(5)("5") == 5 and SEED("0") == 0 and SEED(str(2**63 - 1)) == 2**63 - 1
    assert integer(0, 3)("0") == 0
    for parse, text, message in [
        (count(5), "0", "from 1 to 5, got 0"),
        (count(5), "6", "from 1 to 5, got 6"),
        (SEED, "-1", "from 0 to 2**63 - 1, got -1"),
        (SEED, str(2**63), "2**63 - 1, got 9223372036854775808"),
        (count(5), "x", "'x' is not an integer"),
    ]:
        with pytest.raises(argparse.ArgumentTypeError, match=re.escape(message)):
            parse(text)


OUT_OF_RANGE = [
    ("nmhw", ["deploy", "--backend", "ideal", "--cores", "-3"], "--cores"),
    ("nmhw", ["deploy", "--backend", "ideal", "--seed", "-1"], "--seed"),
    ("nmhw", ["deploy", "--backend", "ideal", "--batch", "100000000000000"], "--batch"),
    ("l2l", ["maml", "evaluate", "--tasks", "-1"], "--tasks"),
    ("l2l", ["maml", "evaluate", "--tasks", "0"], "--tasks"),
    ("l2l", ["maml", "evaluate", "--cores", "-1"], "--cores"),
    ("l2l", ["maml", "evaluate", "--tasks", "100000"], "--tasks"),
    ("l2l", ["maml", "report", "--more-tasks", "-1"], "--more-tasks"),
    ("l2l", ["maml", "train", "--seed", "-1"], "--seed"),
    ("l2l", ["eprop", "evaluate", "--trajectories", "0"], "--trajectories"),
    ("l2l", ["eprop", "train", "--batch", "100000"], "--batch"),
    ("l2l", ["eprop", "report", "--authors-trajectories", "0"], "--authors-trajectories"),
    ("l2l", ["drift", "report", "--tasks", "0"], "--tasks"),
    ("l2l", ["demo", "--seed", "-1"], "--seed"),
    ("l2l", ["drift", "report", "--threads", "-2"], "--threads"),
]


@pytest.mark.parametrize(("prog", "argv", "flag"), OUT_OF_RANGE)
def test_out_of_range_counts_and_seeds_are_usage_errors_before_any_work(capsys, prog, argv, flag):
    """Before: OverflowError, ValueError or RuntimeError tracebacks (or `nan %` and exit 0)."""
    with pytest.raises(SystemExit) as info:
        (nmhw_main if prog == "nmhw" else l2l_main)(argv)
    assert info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith(f"{prog} ") and f"argument {flag}: must be an integer from" in err[-1]
