"""experiments.cli: one-line errors, --debug, and the parse-time range and path checks."""

import argparse

import pytest

from experiments import cli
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


def test_parser_error_is_one_line(capsys):
    parser = cli.ArgumentParser("doc")
    parser.add_argument("--n", type=cli.positive_int, required=True)
    with pytest.raises(SystemExit) as exit_info:
        parser.parse_args(["--n", "0"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert "error: argument --n: expected a positive integer, got '0' (see --help)" in err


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
        with pytest.raises(argparse.ArgumentTypeError, match="expected"):
            kind(text)


def test_output_paths(tmp_path):
    a_file = tmp_path / "file.txt"
    a_file.write_text("x")
    assert cli.output_folder(str(tmp_path / "new" / "deeper")) == str(tmp_path / "new" / "deeper")
    assert cli.output_file(str(tmp_path / "out.png")) == str(tmp_path / "out.png")
    assert cli.output_file(str(a_file)) == str(a_file)
    for kind, text in [(cli.output_folder, a_file), (cli.output_folder, a_file / "sub"),
                       (cli.output_file, a_file / "x.png"), (cli.output_file, tmp_path)]:
        with pytest.raises(argparse.ArgumentTypeError, match="choose another path"):
            kind(str(text))
