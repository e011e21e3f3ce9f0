"""How every command fails: one line on stderr, exit status 2, the traceback only with `--debug`.

A command builds its parser with `ArgumentParser` (bad flags print one line instead of the usage
block), validates flag values at parse time with the type helpers below, and ends with

    if __name__ == "__main__":
        cli.run(main)

A command whose settings live in the run config takes it as every command does: argparse
commands with `ArgumentParser(config=DEFAULT)`, absl ones with `run_config.define_config_flag`.

`run` turns the user errors the project raises (OSError for missing, unreadable or unwritable paths;
ValueError and its subclasses FrameFileError, PredictionFileError, WaymoFileError for bad values
and corrupt files) into `<command>: error: <what was wrong>; <what to do>`. A ValueError raised by
a bug reads the same way, so `--debug` is the way to see where any error came from; any other
exception keeps its traceback.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from experiments import run_config

DEBUG_FLAG = "--debug"
EXIT_USER_ERROR = 2
EXIT_INTERRUPTED = 130
USER_ERRORS = (OSError, ValueError)


def command_name() -> str:
    """The running command's short name, its module under `experiments`: `convert_waymo` for
    `python -m experiments.convert_waymo`, `bench.sparse` for `python -m
    experiments.bench.sparse`."""
    spec = getattr(sys.modules["__main__"], "__spec__", None)
    name = spec.name if spec is not None else Path(sys.argv[0]).stem
    return name.removeprefix("experiments.")


def describe(error: BaseException) -> str:
    """`<what was wrong>; <what to do>` for a user error."""
    if isinstance(error, OSError) and error.strerror:
        where = f"{error.filename}: " if error.filename is not None else ""
        return (f"{where}{error.strerror.lower()}; check that the path exists and that you may "
                "read or write it")
    return str(error) or type(error).__name__


def fail(message: str) -> None:
    """Prints `<command>: error: <message>` on stderr, on one line, and exits with status 2."""
    print(f"{command_name()}: error: {' '.join(message.split())}", file=sys.stderr)
    sys.exit(EXIT_USER_ERROR)


def run(main: Callable[[list[str]], object], argv: Sequence[str] | None = None) -> None:
    """Calls `main(argv)` (default: the command line less `--debug`), reporting user errors in
    one line; with `--debug` they propagate with their traceback."""
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = DEBUG_FLAG in argv
    try:
        main([a for a in argv if a != DEBUG_FLAG])
    except USER_ERRORS as e:
        if debug:
            raise
        fail(describe(e))
    except KeyboardInterrupt:
        if debug:
            raise
        print(f"{command_name()}: interrupted", file=sys.stderr)
        sys.exit(EXIT_INTERRUPTED)


def run_absl(main: Callable[[list[str]], object]) -> None:
    """`run` for a command whose flags absl parses (`main` as for `absl.app.run`): a bad flag
    value is reported in one line too."""
    from absl import app, flags

    flags.DEFINE_boolean("debug", False, "show the traceback of an error instead of one line")

    def parse_flags(argv: list[str]) -> list[str]:
        try:
            argv = flags.FLAGS(argv)
        except run_config.FLAG_ERRORS as e:
            fail(f"{run_config.flag_error_text(e)}; see --helpfull")
        try:
            run_config.check_config_flag(flags.FLAGS)
        except ValueError as e:
            fail(str(e))
        return argv

    run(lambda argv: app.run(main, [sys.argv[0], *argv], flags_parser=parse_flags))


class FlagValueError(argparse.ArgumentTypeError, ValueError):
    """A flag value out of range: argparse shows its message at parse time, and `run` reports it
    when a command checks a value itself (as absl commands do)."""


class ArgumentParser(argparse.ArgumentParser):
    """An argparse parser that reports a bad command line in one line and knows `--debug`.

    Given `config` (the default config file), the command takes the run config as every command
    does (`experiments.run_config`): `--config=FILE` and `--config.SECTION.KEY=VALUE`;
    `parse_args` then returns the locked config as `args.config`."""

    def __init__(self, description: str | None = None, *,
                 config: str | os.PathLike | None = None, **kwargs):
        kwargs.setdefault("formatter_class", argparse.RawDescriptionHelpFormatter)
        kwargs.setdefault("prog", command_name())
        super().__init__(description=description, **kwargs)
        self.add_argument(DEBUG_FLAG, action="store_true",
                          help="show the traceback of an error instead of one line")
        self.takes_config = config is not None
        if self.takes_config:
            shown = os.path.relpath(config) if Path(config).is_absolute() else config
            self.add_argument("--config", default=str(config), metavar="FILE",
                              help=f"{run_config.HELP} (default: {shown})")

    def parse_args(self, args=None, namespace=None):
        if not self.takes_config:
            return super().parse_args(args, namespace)
        overrides, rest = run_config.split_overrides(sys.argv[1:] if args is None else args)
        namespace = super().parse_args(rest, namespace)
        try:
            namespace.config = run_config.load_config(namespace.config, overrides, self.prog)
        except ValueError as e:
            self.error(str(e))
        return namespace

    def error(self, message: str):
        self.exit(EXIT_USER_ERROR, f"{self.prog}: error: {message} (see --help)\n")


def _bounded(kind: type, description: str, low: float, high: float = math.inf,
             low_open: bool = False) -> Callable[[str], int | float]:
    """An argparse `type` that parses `kind` and accepts only `low <= value <= high` (or `low <
    value` with `low_open`), so a meaningless flag value fails at parse time."""

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise FlagValueError(f"expected {description}, got {text!r}") from None
        below = value <= low if low_open else value < low
        if not math.isfinite(value) or below or value > high:
            raise FlagValueError(f"expected {description}, got {text!r}")
        return value

    parse.__name__ = description
    return parse


positive_int = _bounded(int, "a positive integer", 0, low_open=True)
non_negative_int = _bounded(int, "a non-negative integer", 0)
positive_float = _bounded(float, "a positive number", 0.0, low_open=True)
non_negative_float = _bounded(float, "a non-negative number", 0.0)
fraction = _bounded(float, "a number from 0 to 1", 0.0, 1.0)
positive_fraction = _bounded(float, "a number above 0 and at most 1", 0.0, 1.0, low_open=True)


def _nearest_existing(path: Path) -> Path:
    path = path.absolute()
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


def _output(kind: str) -> Callable[[str], str]:
    """An argparse `type` for a `kind` ("file" or "folder") the command will write: fails at parse
    time when the path or a folder above it is the wrong kind of thing, or is not writable, rather
    than after the work is done."""

    def parse(text: str) -> str:
        path = Path(text)
        if path.exists() and path.is_dir() != (kind == "folder"):
            raise FlagValueError(
                f"{text} exists and is not a {kind}; choose another path")
        existing = _nearest_existing(path.parent)
        if not existing.is_dir():
            raise FlagValueError(
                f"{text}: {existing} is a file, so nothing can be written under it; choose "
                "another path")
        target = path if path.exists() else existing
        if not os.access(target, os.W_OK | (os.X_OK if target.is_dir() else 0)):
            raise FlagValueError(
                f"{text}: {target} is not writable; choose another path or fix its permissions")
        return text

    parse.__name__ = f"output {kind}"
    return parse


output_file = _output("file")
output_folder = _output("folder")
