"""Helpers shared by several test files."""
import subprocess
import sys


def run_cli(*args, env=None, timeout=240):
    """The real console entry point in a subprocess (what a user sees)."""
    p = subprocess.run([sys.executable, "-m", "cbl", *args], capture_output=True, text=True,
                       timeout=timeout, env=env)
    return p.returncode, p.stdout, p.stderr


def assert_one_line_error(rc, err):
    assert rc != 0
    lines = [l for l in err.strip().splitlines() if l.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err and "error" in lines[0]


from cbl_core.zenoh_session import free_port  # noqa: E402,F401  (re-exported for the tests)
