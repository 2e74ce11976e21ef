"""Shared fixtures of the test suite."""

import pytest


@pytest.fixture
def cli_fails(capsys):
    """``cli_fails(main, argv, *words)``: the command line ``main(argv)`` reports one line naming
    every one of ``words`` on stderr, with exit code 2 and no traceback; returns the line."""

    def check(main, argv, *words):
        try:
            code = main(argv)
        except SystemExit as exc:  # argparse
            code = exc.code
        err = capsys.readouterr().err
        assert code == 2, err
        lines = err.strip().splitlines()
        assert len(lines) == 1 and "Traceback" not in err, err
        for w in words:
            assert w in lines[0], (w, lines[0])
        return lines[0]

    return check
