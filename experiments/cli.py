"""How every command takes its flags and fails: absl flags of its own, one line on stderr and exit
status 2 for a bad command line or a user error, the traceback only with `--debug`.

A command defines its flags in a function of a `flags.FlagValues` (its own, not absl's global
FLAGS, so that commands can be imported and called side by side in one process, as the tests do),
parses them in `main(argv)` and ends with

    def define_flags(flag_values):
        flags.DEFINE_string("workdir", None, "the run's folder", required=True,
                            flag_values=flag_values)
        cli.define(flag_values, "step", cli.non_negative_int, None, "checkpoint (default: latest)")

    def main(argv=None):
        args = cli.parse_flags(define_flags, argv, doc=__doc__)  # args.workdir, args.step
        ...

    if __name__ == "__main__":
        cli.run(main)

A command whose settings live in the run config passes `config=DEFAULT_FILE` (or
`config=run_config.REQUIRED`): it then takes `--config=FILE` and `--config.SECTION.KEY=VALUE` as
every command does (`experiments.run_config`), and `args.config` is the locked, checked config.

`run` turns the user errors the project raises (OSError for missing, unreadable or unwritable paths;
ValueError and its subclasses FrameFileError, PredictionFileError, WaymoFileError for bad values
and corrupt files) into `<command>: error: <what was wrong>; <what to do>`. A ValueError raised by
a bug reads the same way, so `--debug` is the way to see where any error came from; any other
exception keeps its traceback.
"""

from __future__ import annotations

import math
import os
import re
import sys
import textwrap
import types
from collections.abc import Callable, Sequence
from pathlib import Path

from absl import flags

from experiments import run_config

DEBUG_FLAG = "--debug"
HELP_FLAGS = ("-h", "--help", "--helpshort", "--helpfull")
# absl's words for a required flag left out
MISSING_FLAG = re.compile(r"flag --([\w-]+)=None: Flag --[\w-]+ must have a value other than "
                          r"None\.")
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
    if not flags.FLAGS.is_parsed():  # absl's logging reads its global flags: their defaults
        flags.FLAGS.mark_as_parsed()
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


def flags_help(flag_values: flags.FlagValues) -> str:
    """One entry per flag, by name: `--name: what it is (default: ...)`, the default left out
    where the text gives it or there is none."""
    entries = []
    for name in sorted(flag_values):
        flag = flag_values[name]
        text = f"--{name}: {' '.join(flag.help.split())}"
        default = (flag.default_as_str or "").strip("'\"")
        if os.path.isabs(default):
            default = os.path.relpath(default)
        if "(default" not in flag.help and default not in ("", "[]", "false"):
            text += f" (default: {default})"
        entries.append(textwrap.fill(text, 100, initial_indent="  ", subsequent_indent="      "))
    return "\n".join(entries)


class FlagValueError(ValueError):
    """A flag value out of range: absl reports it at parse time as the flag's error, and `run`
    reports it when a command checks a value itself."""


class _ParseWith(flags.ArgumentParser):
    """An absl flag parser that makes the value with a function of the text (the types below)."""

    def __init__(self, parse: Callable[[str], object]):
        self._parse = parse

    def parse(self, argument):
        return self._parse(argument) if isinstance(argument, str) else argument

    def flag_type(self) -> str:
        return self._parse.__name__


def define(flag_values: flags.FlagValues, name: str, parse: Callable[[str], object], default,
           help: str, *, required: bool = False) -> None:
    """Defines `--name` on `flag_values`, its value `parse(text)` (e.g. `positive_int`, or
    `comma_list(...)`); a default given as text is parsed the same way."""
    separator = getattr(parse, "separator", None)
    serializer = flags.CsvListSerializer(separator) if separator else flags.ArgumentSerializer()
    flags.DEFINE(_ParseWith(parse), name, default, help, flag_values=flag_values,
                 serializer=serializer, required=required)


def parse_flags(define_flags: Callable[[flags.FlagValues], None],
                argv: Sequence[str] | None = None, *, doc: str | None = None,
                config: str | os.PathLike | None = None) -> types.SimpleNamespace:
    """Parses a command's flags (`define_flags` defines them) from `argv` (default: this
    process's command line): the values by name, `-` read as `_` (`--no-png` is `args.no_png`).

    `config`: the command takes the run config, by default from this file
    (`run_config.REQUIRED`: no default); `args.config` is then the locked config, with its
    `--config.KEY=VALUE` overrides applied and every setting checked. `doc`: what `--help`
    prints above the flags. A bad command line exits with one line on stderr and status 2."""
    prog = command_name()
    argv = list(sys.argv[1:] if argv is None else argv)
    flag_values = flags.FlagValues()
    try:
        if config is not None:
            default_path = None if config == run_config.REQUIRED else config
            run_config.define_config_flag(default_path, flag_values, [prog, *argv])
            if default_path is None:
                flags.mark_flag_as_required("config", flag_values=flag_values)
        define_flags(flag_values)
    except run_config.FLAG_ERRORS as e:  # a default the machine does not allow (an output path)
        fail(f"{run_config.flag_error_text(e)} (see --help)")
    if any(a in HELP_FLAGS for a in argv):
        print(f"{doc.strip()}\n\nflags:" if doc else f"{prog} flags:")
        print(flags_help(flag_values))
        sys.exit(0)
    try:
        rest = flag_values([prog, *argv])[1:]
    except run_config.FLAG_ERRORS as e:
        fail(MISSING_FLAG.sub(r"--\1 is required", run_config.flag_error_text(e)) + " (see --help)")
    if rest:
        fail(f"unexpected arguments {rest}; every value goes with its flag, e.g. --workdir=DIR, "
             "and settings with --config.KEY=VALUE (see --help)")
    if config is not None:
        try:
            run_config.check_config_flag(flag_values)
        except ValueError as e:
            fail(str(e))
    return types.SimpleNamespace(**{name.replace("-", "_"): flag_values[name].value
                                    for name in flag_values})


def _bounded(kind: type, description: str, low: float, high: float = math.inf,
             low_open: bool = False) -> Callable[[str], int | float]:
    """A flag type (for `define`) that parses `kind` and accepts only `low <= value <= high`
    (or `low < value` with `low_open`), so a meaningless flag value fails at parse time."""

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
    """A flag type (for `define`) for a `kind` ("file" or "folder") the command will write: fails
    at parse time when the path or a folder above it is the wrong kind of thing, or is not
    writable, rather than after the work is done."""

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


def comma_list(parse: Callable[[str], object]) -> Callable[[str], list]:
    """A flag type for a comma-separated list, `--split=train,val`: each item `parse(item)`;
    an empty value is the empty list."""

    def parse_list(text: str) -> list:
        return [parse(item.strip()) for item in text.split(",") if item.strip()]

    parse_list.__name__ = f"comma-separated list of {parse.__name__}"
    parse_list.separator = ","
    return parse_list


def choice(*choices: str) -> Callable[[str], str]:
    """A flag type accepting one of `choices` (for `comma_list`; a single choice is
    `flags.DEFINE_enum`)."""

    def parse(text: str) -> str:
        if text not in choices:
            raise FlagValueError(f"expected one of {', '.join(choices)}, got {text!r}")
        return text

    parse.__name__ = "one of " + "|".join(choices)
    return parse
