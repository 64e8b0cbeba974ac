"""``tests/scripts.py``: a script run forked from the preloaded process gives what ``python SCRIPT`` gives."""

import subprocess
import sys

import pytest

from tests.scripts import run_command, run_script

SCRIPT = """
import atexit, os, sys
atexit.register(lambda: print("atexit ran"))
print(sys.argv[1:], os.getcwd(), os.environ.get("PROBE_VALUE"), sys.path[0] == os.path.dirname(__file__))
print("to stderr", file=sys.stderr)
if sys.argv[1] == "raise":
    raise ValueError("boom")
sys.exit(sys.argv[1] if sys.argv[1] == "message" else int(sys.argv[1]))
"""


@pytest.mark.parametrize("arg", ["0", "3", "message", "raise"])
def test_a_forked_script_prints_and_exits_as_the_interpreter_runs_it(arg, tmp_path):
    script = tmp_path / "probe.py"
    script.write_text(SCRIPT)
    env = {"PROBE_VALUE": "seen", "PATH": "/usr/bin:/bin"}
    real = subprocess.run([sys.executable, str(script), arg], capture_output=True, text=True, cwd=tmp_path, env=env)
    forked = run_script(script, arg, cwd=tmp_path, env=env)
    assert (forked.returncode, forked.stdout) == (real.returncode, real.stdout)
    if arg == "raise":  # the traceback's last line; the frames above it differ (runpy's own)
        assert forked.stderr.splitlines()[-1] == real.stderr.splitlines()[-1] == "ValueError: boom"
    else:
        assert forked.stderr == real.stderr


def test_a_script_past_its_timeout_is_killed_and_other_commands_run_as_subprocesses(tmp_path):
    script = tmp_path / "sleeps.py"
    script.write_text("import time\ntime.sleep(60)\n")
    with pytest.raises(subprocess.TimeoutExpired):
        run_script(script, timeout=1)
    proc = run_command([sys.executable, "-c", "print('real')"], cwd=tmp_path)
    assert proc.stdout == "real\n" and proc.returncode == 0
    with pytest.raises(subprocess.CalledProcessError) as missing:
        run_command([sys.executable, str(script.with_name("missing.py"))], cwd=tmp_path, check=True)
    assert missing.value.returncode == 2  # the interpreter's own "can't open file"
