"""``run_script``: ``python SCRIPT ARGS`` for the end-to-end tests, without paying the imports each time.

A recipe run in a fresh interpreter spends ~6 s importing torch, torchrl, tensordict, scikit-learn and
dm_control before its first line, and the suite runs ~40 of them. Here one process per test worker
imports them once (the standard library's forkserver, which never runs a torch op, so it holds no
thread pools that a fork would break), and each script runs in a process forked from it: a fresh
process as ``python SCRIPT`` gives (its own globals, seeds, threads, logging, exit status, captured
stdout/stderr), with its imports already done. What only a real interpreter start shows (the console
scripts, ``python -c`` probes of what is imported, signals) keeps using ``subprocess``.
"""

from __future__ import annotations

import multiprocessing
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# Imported once, by the forkserver: what every recipe, benchmark and example imports first (intersad
# first: it sets the environment its dependencies read as they import, e.g. MUJOCO_GL).
PRELOAD = ["intersad", "torch", "torchrl.envs", "torchrl.collectors", "torchrl.data", "tensordict", "sklearn.ensemble",
           "sklearn.svm", "sklearn.neighbors", "sklearn.metrics", "scipy.stats", "dm_control.suite", "mujoco",
           "hydra", "omegaconf", "matplotlib.pyplot", "intersad.run", "intersad.evaluation", "components.registry"]
_context = None


def _forkserver():
    global _context
    if _context is None:
        _context = multiprocessing.get_context("forkserver")
        _context.set_forkserver_preload(PRELOAD)
    return _context


def _main(script: str, args: list[str], cwd: str, env: dict, out: str, err: str) -> None:
    """In the forked child: what ``python script *args`` does after the interpreter starts."""
    import atexit
    import runpy
    import traceback
    import warnings

    os.environ.clear()
    os.environ.update(env)
    if os.environ.get("PYTHONWARNINGS"):
        warnings.simplefilter(os.environ["PYTHONWARNINGS"])
    os.chdir(cwd)
    for fd, path in ((1, out), (2, err)):
        os.dup2(os.open(path, os.O_WRONLY | os.O_TRUNC), fd)
    sys.argv = [script, *args]
    sys.path.insert(0, str(Path(script).resolve().parent))  # as the interpreter puts the script's folder first
    code = 0
    try:
        runpy.run_path(script, run_name="__main__")
    except SystemExit as e:
        code = 0 if e.code is None else e.code
        if not isinstance(code, int):  # sys.exit("message"): the interpreter prints it, status 1
            print(code, file=sys.stderr)
            code = 1
    except BaseException:
        traceback.print_exc()
        code = 1
    atexit._run_exitfuncs()  # multiprocessing's child skips them; an interpreter exit runs them
    sys.stdout.flush(), sys.stderr.flush()
    os._exit(code)


def run_script(script, *args, cwd=ROOT, env: dict | None = None, timeout: float = 600) -> subprocess.CompletedProcess:
    """``subprocess.run([sys.executable, script, *args], capture_output=True, text=True, ...)``, forked
    from a process with the heavy imports done; raises ``subprocess.TimeoutExpired`` past ``timeout``."""
    args = [str(a) for a in args]
    command = [sys.executable, str(script), *args]  # what the result reports, as subprocess's would
    with tempfile.TemporaryDirectory() as tmp:
        out, err = Path(tmp) / "stdout", Path(tmp) / "stderr"
        out.touch(), err.touch()
        env = dict(os.environ if env is None else env)  # the caller's, as subprocess passes it (not the forkserver's)
        child = _forkserver().Process(target=_main, args=(str(script), args, str(cwd), env, str(out), str(err)))
        child.start()
        child.join(timeout)
        if child.is_alive():
            child.kill()
            child.join()
            raise subprocess.TimeoutExpired(command, timeout, out.read_text(), err.read_text())
        return subprocess.CompletedProcess(command, child.exitcode, out.read_text(), err.read_text())


def run_command(command, *, cwd=ROOT, env: dict | None = None, timeout: float = 600,
                check: bool = False) -> subprocess.CompletedProcess:
    """``subprocess.run(command, capture_output=True, text=True, ...)``: a ``python SCRIPT.py ...`` command
    through ``run_script``, any other (a console script, ``python -c``, a missing file) as a real subprocess."""
    command = [str(c) for c in command]
    if command[0] == sys.executable and len(command) > 1 and (Path(cwd) / command[1]).is_file():
        proc = run_script(Path(cwd) / command[1], *command[2:], cwd=cwd, env=env, timeout=timeout)
    else:
        proc = subprocess.run(command, capture_output=True, text=True, cwd=cwd, env=env, timeout=timeout)
    if check:
        proc.check_returncode()
    return proc
