"""The ``sqpd`` parser: every flag of every sub-command has help that shows its default, every
service setting is a ``sqpd serve`` flag, and a mistyped flag is answered with the sub-command's
usage."""

from __future__ import annotations

import argparse
import typing
from collections.abc import Iterator

import pytest

from sqpd.client.schema import SegmenterName
from sqpd.service.cli import (
    SEGMENTERS,
    CommandParser,
    HelpFormatter,
    StartError,
    build_parser,
    main,
    serve_settings,
)
from sqpd.service.settings import Settings

SWITCHES = (argparse._StoreTrueAction, argparse._StoreFalseAction, argparse._StoreConstAction)


def commands(
    parser: argparse.ArgumentParser, path: tuple[str, ...] = ()
) -> Iterator[tuple[tuple[str, ...], argparse.ArgumentParser]]:
    """Every (sub-)command parser below ``parser`` with its words, e.g. ("data", "generate")."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield (*path, name), sub
                yield from commands(sub, (*path, name))


def flags(parser: argparse.ArgumentParser) -> list[argparse.Action]:
    skip = (argparse._HelpAction, argparse._VersionAction, argparse._SubParsersAction)
    return [a for a in parser._actions if not isinstance(a, skip)]


def shown_help(parser: argparse.ArgumentParser, action: argparse.Action) -> str:
    formatter = parser._get_formatter()
    assert isinstance(formatter, HelpFormatter)
    text = formatter._get_help_string(action) or ""
    params = {"default": action.default, "prog": parser.prog}
    return text % params if "%(" in text else text


ALL = list(commands(build_parser()))
SERVE = dict(ALL)["serve",]


@pytest.mark.parametrize(("words", "parser"), ALL, ids=[" ".join(w) for w, _ in ALL])
def test_every_flag_has_help_showing_its_default(
    words: tuple[str, ...], parser: argparse.ArgumentParser
) -> None:
    assert parser.prog == f"sqpd {' '.join(words)}"
    for action in flags(parser):
        name = "/".join(action.option_strings) or action.dest
        assert (action.help or "").strip(), f"sqpd {' '.join(words)} {name}: no help"
        if action.option_strings and not action.required and not isinstance(action, SWITCHES):
            assert "default" in shown_help(parser, action), f"{name}: the help hides the default"
    parser.format_help()  # every help string formats


def test_serve_help_has_a_description_and_groups() -> None:
    assert SERVE.description is not None
    assert "exit status 2" in SERVE.description
    text = SERVE.format_help()
    for group in ("HTTP:", "models:", "batching and limits:", "Zenoh:", "logging:"):
        assert group in text


def test_every_setting_is_a_serve_flag_with_its_default() -> None:
    by_field = {a.dest: a for a in flags(SERVE)}
    missing = set(Settings.model_fields) - set(by_field)
    assert not missing, f"settings without a flag: {sorted(missing)}"
    for name, field in Settings.model_fields.items():
        text = by_field[name].help or ""
        assert f"SQPD_{name.upper()}" in text, name
        default = field.get_default(call_default_factory=True)
        if isinstance(default, int | float | str) and not isinstance(default, bool):
            assert f"(default: {default};" in text, (name, default, text)
        elif isinstance(default, list) and default:
            assert f"(default: {', '.join(default)};" in text, (name, default, text)
    for flag in ("--segmenter", "--token", "--table-z", "--max-points", "--request-timeout-s"):
        assert flag in SERVE.format_help()
    assert by_field["segmenter"].choices == SEGMENTERS == typing.get_args(SegmenterName)


def parse_serve(*argv: str) -> Settings:
    return serve_settings(build_parser().parse_args(["serve", *argv]))


@pytest.fixture
def no_sqpd_env(monkeypatch: pytest.MonkeyPatch) -> pytest.MonkeyPatch:
    import os

    for key in list(os.environ):
        if key.startswith("SQPD_"):
            monkeypatch.delenv(key)
    return monkeypatch


def test_flags_override_the_environment(no_sqpd_env: pytest.MonkeyPatch) -> None:
    no_sqpd_env.setenv("SQPD_PORT", "8123")
    no_sqpd_env.setenv("SQPD_TABLE_Z", "0.5")
    settings = parse_serve("--table-z", "0.7", "--segmenter", "learned", "--max-points", "900",
                           "--request-timeout-s", "2.5", "--no-zenoh", "--zenoh-listen",
                           "tcp/127.0.0.1:1", "--zenoh-listen", "tcp/127.0.0.1:2")  # fmt: skip
    assert settings.port == 8123
    assert settings.table_z == 0.7
    assert settings.segmenter == "learned"
    assert settings.max_points == 900
    assert settings.request_timeout_s == 2.5
    assert settings.zenoh_enabled is False
    assert settings.zenoh_listen == ["tcp/127.0.0.1:1", "tcp/127.0.0.1:2"]


def test_nested_settings_take_key_value_flags(no_sqpd_env: pytest.MonkeyPatch) -> None:
    no_sqpd_env.setenv("SQPD_REPULSION__TOLERANCE", "0.01")
    settings = parse_serve("--repulsion", "max_iterations=7", "--measurement", "voxel_size=0.002")
    assert settings.repulsion.max_iterations == 7
    assert settings.repulsion.tolerance == 0.01  # the environment's, merged
    assert settings.measurement.voxel_size == 0.002
    with pytest.raises(StartError, match=r"^invalid settings: repulsion\.bogus: "):
        parse_serve("--repulsion", "bogus=1")


def test_the_token_comes_from_the_flag_or_the_environment(
    no_sqpd_env: pytest.MonkeyPatch,
) -> None:
    assert parse_serve().auth_token is None
    no_sqpd_env.setenv("SQPD_AUTH_TOKEN", "from-env-s3cret")
    from_env = parse_serve()
    assert from_env.auth_token is not None
    assert from_env.auth_token.get_secret_value() == "from-env-s3cret"
    assert "from-env-s3cret" not in repr(from_env)
    flag = parse_serve("--token", "from-flag-s3cret").auth_token
    assert flag is not None
    assert flag.get_secret_value() == "from-flag-s3cret"


@pytest.mark.parametrize(
    ("argv", "usage", "message"),
    [
        (["serve", "--prot", "8000"], "usage: sqpd serve ", "unrecognized arguments: --prot 8000"),
        (["serve", "--port", "eighty"], "usage: sqpd serve ", "argument --port: invalid int"),
        (["demo", "--scene", "2", "--seeed", "1"], "usage: sqpd demo ", "arguments: --seeed 1"),
        (["data", "generate", "out", "--trian", "1"], "usage: sqpd data generate ", "--trian"),
        (["eval", "--limt", "3"], "usage: sqpd eval ", "unrecognized arguments: --limt 3"),
        (["--verbose", "serve"], "usage: sqpd [-h]", "unrecognized arguments: --verbose"),
    ],
)
def test_a_mistyped_flag_shows_the_sub_command_usage(
    argv: list[str], usage: str, message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith(usage), err
    assert message in err.splitlines()[-1]
    command = usage.removeprefix("usage: ").split(" [")[0].strip()
    assert err.splitlines()[-1].startswith(f"{command}: error: ")


def test_without_exit_on_error_an_unknown_flag_raises() -> None:
    parser = CommandParser(prog="sqpd x", exit_on_error=False)
    parser.add_argument("--known", type=int, default=1)
    with pytest.raises(argparse.ArgumentError, match="unrecognized arguments: --unknown"):
        parser.parse_known_args(["--unknown"])
    with pytest.raises(argparse.ArgumentError, match="invalid int value"):
        parser.parse_known_args(["--known", "one"])
    assert parser.parse_known_args(["--known", "2"])[0].known == 2
