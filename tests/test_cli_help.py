"""`viobench --help` everywhere: every option of every subcommand says what it does."""

from __future__ import annotations

import argparse
from collections.abc import Iterator

import pytest

from viobench import cli


def subcommands(parser: argparse.ArgumentParser, path: str = "viobench"
                ) -> Iterator[tuple[str, argparse.ArgumentParser, argparse._SubParsersAction | None]]:
    """(command path, parser, its subparsers action or None) for the parser and every subparser below it."""
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    yield path, parser, subs[0] if subs else None
    for action in subs:
        for name, sub in action.choices.items():
            yield from subcommands(sub, f"{path} {name}")


def has_help(action: argparse.Action) -> bool:
    return bool(action.help and action.help.strip() and action.help != argparse.SUPPRESS)


@pytest.fixture(scope="module")
def commands() -> list[tuple[str, argparse.ArgumentParser, argparse._SubParsersAction | None]]:
    return list(subcommands(cli.build_parser()))


def test_the_walk_reaches_every_subcommand(commands):
    paths = {path for path, _, _ in commands}
    for want in ("viobench data prepare", "viobench data info", "viobench data verify", "viobench run",
                 "viobench list", "viobench train", "viobench ablation"):
        assert want in paths, sorted(paths)


def test_every_option_has_help(commands):
    missing = [f"{path} {'/'.join(a.option_strings)}" for path, parser, _ in commands for a in parser._actions
               if a.option_strings and not isinstance(a, argparse._HelpAction) and not has_help(a)]
    assert not missing, "options without help:\n" + "\n".join(missing)


def test_every_positional_and_subcommand_has_help(commands):
    missing = [f"{path} {a.dest}" for path, parser, _ in commands for a in parser._actions
               if not a.option_strings and not isinstance(a, argparse._SubParsersAction) and not has_help(a)]
    for path, _, subs in commands:  # argparse lists a subcommand in _choices_actions only when it has help
        helped = {id(subs.choices[c.dest]) for c in subs._choices_actions if has_help(c)} if subs else set()
        missing += [f"{path} {name}" for name, sub in (subs.choices.items() if subs else ()) if id(sub) not in helped]
    assert not missing, "positional arguments and subcommands without help:\n" + "\n".join(missing)


def test_run_help_prints_the_run_usage(capsys):
    with pytest.raises(SystemExit) as ei:
        cli.main(["run", "--help"])
    assert ei.value.code == 0
    first = capsys.readouterr().out.splitlines()[0]
    assert first.startswith("usage: viobench run"), f"`viobench run --help` printed {first!r}"
