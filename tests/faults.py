"""Run a recipe that kills itself (SIGKILL, as ``kill -9`` or a power cut) at one chosen instant.

    python tests/faults.py POINT N recipes/intersad_t.py preset=smoke run_dir=DIR ...

The N-th time the process reaches POINT, it dies:

- ``step``: right after an optimiser step (training of the paper loop, its ablations and DDPG);
- ``objective``: as the probe search hands a batch of candidates to be scored (``ScorePool.score``);
- ``submit``: right after a candidate is handed to a worker process (``workers`` > 1): the workers
  are starting up or scoring;
- ``probe``: as the evaluation starts probing a test fleet;
- ``replace``: just before a file is renamed into place (a checkpoint, a search state, a
  ``config.json``): everything of that write is on disk except the rename;
- ``save``: half-way through writing a ``torch.save`` file (a truncated temporary file is left);
- ``dump``: right after the replay buffer's storage metadata is dumped, before its checkpoint;
- ``log``: as a scalar is written to a CSV log (torchrl's ``CSVExperiment.add_scalar``);
- ``hold``: not a kill: the process waits, as the probe search hands its N-th batch to be scored,
  until the file named by ``INTERSAD_RELEASE`` exists (a run caught mid-way, holding its directory).

``python tests/faults.py trace 0 RECIPE ...`` kills nothing and prints every point's calls, numbered
(``fault-trace: replace#3 .../checkpoint.pt``), to choose kill points from.

Used by ``tests/test_reliability.py``; nothing here is imported by the package.
"""

import io
import os
import runpy
import signal
import sys
import time


def _die():
    sys.stdout.flush()
    os.kill(os.getpid(), signal.SIGKILL)


def _on_call(owner, name: str, n: int, after: bool = False, point: str | None = None) -> None:
    original, calls = getattr(owner, name), [0]

    def wrapper(*args, **kwargs):
        calls[0] += 1
        call = calls[0]  # this call's number, whatever other threads count meanwhile
        if point is not None:  # tracing
            detail = next((str(a) for a in args[1:2] if isinstance(a, (str, os.PathLike))), "")
            print(f"fault-trace: {point}#{call} {detail}", file=sys.stderr, flush=True)
            return original(*args, **kwargs)
        if call == n and not after:
            _die()
        out = original(*args, **kwargs)
        if call == n:
            _die()
        return out

    setattr(owner, name, wrapper)


def _half_save(n: int) -> None:
    import torch

    original, calls = torch.save, [0]

    def save(obj, f, *args, **kwargs):
        calls[0] += 1
        if calls[0] != n:
            return original(obj, f, *args, **kwargs)
        buffer = io.BytesIO()
        original(obj, buffer, *args, **kwargs)
        data = buffer.getvalue()[: len(buffer.getvalue()) // 2]
        if hasattr(f, "write"):
            f.write(data)
            f.flush()
        else:
            with open(f, "wb") as out:
                out.write(data)
        _die()

    torch.save = save


POINTS = ("step", "objective", "submit", "probe", "replace", "dump", "log")


def install(point: str, n: int, trace: bool = False) -> None:
    if point == "trace":
        for p in POINTS:
            install(p, 0, trace=True)
        return
    kw = {"point": point} if trace else {}
    if point == "step":
        import torch

        _on_call(torch.optim.Adam, "step", n, after=True, **kw)
    elif point == "objective":
        from intersad.workers import ScorePool

        _on_call(ScorePool, "score", n, **kw)
    elif point == "submit":
        from concurrent.futures import ProcessPoolExecutor

        _on_call(ProcessPoolExecutor, "submit", n, after=True, **kw)
    elif point == "probe":
        import intersad.evaluation

        _on_call(intersad.evaluation, "probe", n, **kw)
    elif point == "replace":
        _on_call(os, "replace", n, **kw)
    elif point == "save":
        _half_save(n)
    elif point == "dump":
        from torchrl.data import LazyMemmapStorage

        _on_call(LazyMemmapStorage, "dumps", n, after=True, **kw)
    elif point == "hold":
        from intersad.workers import ScorePool

        original, calls = ScorePool.score, [0]

        def score(*args, **kwargs):
            calls[0] += 1
            while calls[0] == n and not os.path.exists(os.environ["INTERSAD_RELEASE"]):
                time.sleep(0.1)
            return original(*args, **kwargs)

        ScorePool.score = score
    elif point == "log":
        from torchrl.record.loggers.csv import CSVExperiment

        _on_call(CSVExperiment, "add_scalar", n, **kw)
    else:
        raise SystemExit(f"unknown point {point!r}")


if __name__ == "__main__":
    point, n, recipe, *overrides = sys.argv[1:]
    install(point, int(n))
    sys.argv = [recipe, *overrides]
    sys.path.insert(0, os.path.dirname(os.path.abspath(recipe)))
    runpy.run_path(recipe, run_name="__main__")
