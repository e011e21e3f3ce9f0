"""experiments.cli: one-line errors, --debug, the flags of a command, and the parse-time range
and path checks."""

import pytest
from absl import flags

from experiments import cli, run_config
from voxelkp_jax.data.frame import FrameFileError


def _raiser(error: BaseException):
    def main(argv):
        raise error
    return main


@pytest.mark.parametrize("error, expected", [
    (FileNotFoundError(2, "No such file or directory", "data/x.npz"),
     "data/x.npz: no such file or directory; check that the path"),
    (FrameFileError("ds/index.json: corrupt dataset index; rewrite it"),
     "ds/index.json: corrupt dataset index; rewrite it"),
    (ValueError("two\nlines"), "two lines"),
])
def test_run_reports_a_user_error_in_one_line_with_status_2(capsys, error, expected):
    with pytest.raises(SystemExit) as exit_info:
        cli.run(_raiser(error), [])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and ": error: " + expected in err


def test_run_with_debug_shows_the_traceback_and_hides_the_flag_from_main():
    seen = []

    def main(argv):
        seen.append(argv)
        raise FrameFileError("bad")

    with pytest.raises(FrameFileError):
        cli.run(main, ["--x", "1", "--debug"])
    assert seen == [["--x", "1"]]


def test_run_lets_bugs_keep_their_traceback():
    with pytest.raises(ZeroDivisionError):
        cli.run(_raiser(ZeroDivisionError()), [])


def test_run_returns_quietly_on_success(capsys):
    cli.run(lambda argv: None, ["a"])
    assert capsys.readouterr().err == ""


def _define(flag_values):
    cli.define(flag_values, "n", cli.positive_int, None, "a count", required=True)
    cli.define(flag_values, "items", cli.comma_list(cli.choice("a", "b")), "a", "some items")
    flags.DEFINE_boolean("no-png", False, "no pictures", flag_values=flag_values)
    flags.DEFINE_multi_string("workdir", [], "runs", flag_values=flag_values)


def test_parse_flags_gives_the_values_by_name():
    args = cli.parse_flags(_define, ["--n", "3", "--items=b,a", "--no-png", "--workdir=x",
                                     "--workdir", "y"])
    assert (args.n, args.items, args.no_png, args.workdir) == (3, ["b", "a"], True, ["x", "y"])
    defaults = cli.parse_flags(_define, ["--n=1"])
    assert (defaults.items, defaults.no_png, defaults.workdir) == (["a"], False, [])


def test_parse_flags_can_be_called_again_in_one_process():
    # Each call has flags of its own: absl's global FLAGS would refuse the second definition.
    assert [cli.parse_flags(_define, [f"--n={n}"]).n for n in (1, 2)] == [1, 2]


@pytest.mark.parametrize("argv, expected", [
    (["--n", "0"], "flag --n=0: expected a positive integer, got '0' (see --help)"),
    (["--n=1", "--items=a,c"], "flag --items=a,c: expected one of a, b, got 'c' (see --help)"),
    ([], "--n is required (see --help)"),
    (["--n=1", "--bogus=2"], "Unknown command line flag 'bogus' (see --help)"),
    (["--n=1", "stray"], "unexpected arguments ['stray']"),
])
def test_a_bad_command_line_is_one_line_with_status_2(capsys, argv, expected):
    with pytest.raises(SystemExit) as exit_info:
        cli.parse_flags(_define, argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and ": error: " + expected in err


def test_help_lists_every_flag_and_exits_0(capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli.parse_flags(_define, ["--help"], doc="Does a thing.")
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith("Does a thing.\n\nflags:\n")
    assert "--items: some items (default: a)" in out and "--n: a count\n" in out


def test_the_config_flag_takes_overrides_and_is_checked(capsys):
    args = cli.parse_flags(_define, ["--n=1", "--config.train.num_steps=7"],
                           config="experiments/configs/synthetic_demo.py")
    assert args.config.train.num_steps == 7
    with pytest.raises(SystemExit):
        cli.parse_flags(_define, ["--n=1", "--config.train.num_step=7"],
                        config="experiments/configs/synthetic_demo.py")
    assert "unknown setting config.train.num_step; did you mean config.train.num_steps?" in (
        capsys.readouterr().err)
    with pytest.raises(SystemExit):
        cli.parse_flags(_define, ["--n=1"], config=run_config.REQUIRED)
    assert "error: --config is required (see --help)" in capsys.readouterr().err


@pytest.mark.parametrize("kind, good, bad", [
    (cli.positive_int, {"1": 1, "7": 7}, ["0", "-1", "1.5", "x"]),
    (cli.non_negative_int, {"0": 0, "3": 3}, ["-1", "x"]),
    (cli.positive_float, {"0.5": 0.5, "2": 2.0}, ["0", "-5", "nan", "inf", "x"]),
    (cli.non_negative_float, {"0": 0.0, "0.25": 0.25}, ["-1", "-0.01", "nan"]),
    (cli.fraction, {"0": 0.0, "1": 1.0, "0.5": 0.5}, ["-0.1", "1.01", "nan"]),
    (cli.positive_fraction, {"1": 1.0, "0.5": 0.5}, ["0", "1.5"]),
])
def test_range_types(kind, good, bad):
    for text, value in good.items():
        assert kind(text) == value
    for text in bad:
        with pytest.raises(cli.FlagValueError, match="expected"):
            kind(text)


def test_output_paths(tmp_path):
    a_file = tmp_path / "file.txt"
    a_file.write_text("x")
    assert cli.output_folder(str(tmp_path / "new" / "deeper")) == str(tmp_path / "new" / "deeper")
    assert cli.output_file(str(tmp_path / "out.png")) == str(tmp_path / "out.png")
    assert cli.output_file(str(a_file)) == str(a_file)
    for kind, text in [(cli.output_folder, a_file), (cli.output_folder, a_file / "sub"),
                       (cli.output_file, a_file / "x.png"), (cli.output_file, tmp_path)]:
        with pytest.raises(cli.FlagValueError, match="choose another path"):
            kind(str(text))
