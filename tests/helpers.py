"""Helpers shared by several test files."""
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]  # the repository's root


def run_cli(*args, env=None, timeout=240):
    """The real console entry point in a subprocess (what a user sees)."""
    p = subprocess.run([sys.executable, "-m", "cbl", *args], capture_output=True, text=True,
                       timeout=timeout, env=env)
    return p.returncode, p.stdout, p.stderr


def run_main(*args):
    """The CLI's `main()` in this process: the same parser, handlers and one-line errors as
    the console entry point (`run_cli`), without a new interpreter importing torch and
    ManiSkill each time. For bad values; a few tests keep `run_cli` for the entry point."""
    import contextlib
    import io
    import signal

    from cbl.cli import main

    out, err = io.StringIO(), io.StringIO()
    saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}  # cbl actors sets its own
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                rc = main([str(a) for a in args])
            except SystemExit as e:  # argparse: --help, or a usage error
                rc = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    finally:
        for s, h in saved.items():
            signal.signal(s, h)
    return rc, out.getvalue(), err.getvalue()


def assert_one_line_error(rc, err):
    assert rc != 0
    lines = [l for l in err.strip().splitlines() if l.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err and "error" in lines[0]


from cbl_core.zenoh_session import free_port  # noqa: E402,F401  (re-exported for the tests)
