"""Every option of every ``usignal3d`` command has help text that shows its default."""

from __future__ import annotations

import argparse

import pytest

from napari_usignal3d.cli import COMMANDS, HelpFormatter, build_parser


def _commands() -> dict[str, argparse.ArgumentParser]:
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(sub.choices)


def _options(p: argparse.ArgumentParser):
    for a in p._actions:
        if a.option_strings and not isinstance(a, (argparse._HelpAction, argparse._VersionAction)):
            yield a


def test_every_command_is_registered_with_help():
    commands = _commands()
    assert set(commands) == set(COMMANDS)
    for name, p in commands.items():
        assert p.description or p.format_usage(), name
        assert p.formatter_class is HelpFormatter, name


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_every_option_has_help_and_shows_its_default(command):
    p = _commands()[command]
    formatter = p._get_formatter()
    problems = []
    for action in _options(p):
        flag = "/".join(action.option_strings)
        if not action.help:
            problems.append(f"{flag}: no help text")
            continue
        shown = formatter._get_help_string(action) % {"default": action.default}
        takes_value = action.nargs != 0
        if takes_value and not action.required and "default" not in shown.lower():
            problems.append(f"{flag}: the help does not say its default: {action.help!r}")
    assert not problems, f"usignal3d {command}:\n" + "\n".join(problems)


def test_defaults_appear_in_the_rendered_help():
    text = _commands()["spectrum"].format_help()
    assert "(default: 30)" in " ".join(text.split())  # --max-level
    assert "(default: cotan)" not in text  # the Laplacian help names its default itself
    text = " ".join(_commands()["analyze"].format_help().split())
    assert "channel to segment (default: 0)" in text
    assert "--mode {otsu,two_level,threshold," in text and "(default otsu)" in text


def test_top_level_options_have_help():
    for action in _options(build_parser()):
        assert action.help, action.option_strings
