"""Running ``cgen-tool`` in-process from a test, and what its errors must look like."""

from __future__ import annotations

import sys

from cgen_tool.app.cli import main


def run_cli(monkeypatch, capsys, *args: str) -> tuple[int, str, str]:
    """Run ``cgen-tool ARGS`` through the real entry point: ``(exit code, stdout, stderr)``."""
    monkeypatch.setattr(sys, "argv", ["cgen-tool", *args])
    code = 0
    try:
        main()
    except SystemExit as exc:
        code = 0 if exc.code is None else exc.code if isinstance(exc.code, int) else 1  # as Python exits
    out = capsys.readouterr()
    return code, out.out, out.err


def assert_one_line_error(code: int, err: str, *needles: str) -> None:
    """A non-zero exit with one ``error: ...`` line holding every needle, and no traceback."""
    assert code != 0
    lines = [line for line in err.strip().splitlines() if line]
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert "Traceback" not in err
    for needle in needles:
        assert needle in lines[0]
