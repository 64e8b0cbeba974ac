"""Mutation testing: plant one small bug at a time in the core modules and check the suite catches it.

    python tests/mutation.py                          # every core module, 2 workers
    python tests/mutation.py intersad/metrics.py      # one module
    python tests/mutation.py --list                   # the mutants, without running them

A mutant changes one AST node of one module: an arithmetic or augmented-assignment operator
(``+ -``, ``* /``, ``// **`` to ``*``), a comparison (``< <=``, ``> >=``, ``== !=``, ``is``,
``in``), a boolean operator (``and or``), a dropped ``not`` or unary minus (of an expression; a
negative literal is a number), a number (``n -> n+1``) or a boolean constant. Nothing inside a
``raise``, a ``warnings.warn`` or a progress bar (``tqdm``, ``bar.*``) is mutated: what is only
shown to a person is not behaviour the suite pins down.

The third-party stack (torch, MuJoCo, torchrl, ...) is imported once; each mutant runs in a forked
child that imports ``intersad``/``components`` afresh, the mutated module served from its mutated
AST by an import hook, and runs that module's test files (``TESTS``) with ``pytest -x``. A mutant
is *killed* when a test fails or the run exceeds its timeout (3x the unmutated run, at least 60 s).
Mutants judged equivalent (no behaviour can tell them apart) are listed, with the reason, in
``tests/equivalent_mutants.txt`` and counted apart. The run writes its whole result as JSON
(``--out``) and prints the survivors.
"""

from __future__ import annotations

import argparse
import ast
import copy
import functools
import importlib.abc
import importlib.util
import json
import os
import shutil
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

# Module -> the test files that exercise it (a mutant counts as killed only by these).
TESTS = {
    "intersad/systems_env.py": ["tests/test_fleet.py", "tests/test_bodies.py", "tests/test_population.py"],
    "intersad/fleet.py": ["tests/test_fleet.py", "tests/test_bodies.py"],
    "intersad/defect_edits.py": ["tests/test_defects.py"],
    "intersad/losses.py": ["tests/test_losses.py", "tests/test_population.py"],  # a population's losses too
    "intersad/training.py": ["tests/test_training.py", "tests/test_population.py"],
    "intersad/population.py": ["tests/test_population.py"],
    "intersad/stacking.py": ["tests/test_population.py"],
    "intersad/backends.py": ["tests/test_fleet.py", "tests/test_bodies.py", "tests/test_population.py"],
    "intersad/evaluation.py": ["tests/test_evaluation.py",
                               "tests/test_reliability.py::test_systems_that_diverge_are_ranked_first_by_every_method"
                               "_and_counted",
                               "tests/test_reliability.py::test_unstable_first_lifts_exactly_the_unstable_above_the_"
                               "rest_keeping_their_order"],
    "intersad/features.py": ["tests/test_detectors.py", "tests/test_evaluation.py"],
    "intersad/metrics.py": ["tests/test_detectors.py", "tests/test_evaluation.py"],
}
EQUIVALENTS = ROOT / "tests" / "equivalent_mutants.txt"
# Imported once in the parent so that each child starts warm; never ``intersad`` or ``components``.
PRELOAD = ("numpy", "torch", "tensordict", "torchrl.envs", "torchrl.collectors", "torchrl.data", "torchrl.objectives",
           "mujoco", "dm_control.suite", "sklearn.ensemble", "sklearn.neighbors", "sklearn.metrics", "hydra",
           "omegaconf", "hypothesis", "pytest", "matplotlib.pyplot")

_BIN = {ast.Add: ast.Sub, ast.Sub: ast.Add, ast.Mult: ast.Div, ast.Div: ast.Mult, ast.FloorDiv: ast.Mult,
        ast.Pow: ast.Mult, ast.Mod: ast.Mult}
_CMP = {ast.Lt: ast.LtE, ast.LtE: ast.Lt, ast.Gt: ast.GtE, ast.GtE: ast.Gt, ast.Eq: ast.NotEq, ast.NotEq: ast.Eq,
        ast.Is: ast.IsNot, ast.IsNot: ast.Is, ast.In: ast.NotIn, ast.NotIn: ast.In}
_BOOL = {ast.And: ast.Or, ast.Or: ast.And}
_SYMBOL = {ast.Add: "+", ast.Sub: "-", ast.Mult: "*", ast.Div: "/", ast.FloorDiv: "//", ast.Pow: "**", ast.Mod: "%",
           ast.Lt: "<", ast.LtE: "<=", ast.Gt: ">", ast.GtE: ">=", ast.Eq: "==", ast.NotEq: "!=", ast.Is: "is",
           ast.IsNot: "is not", ast.In: "in", ast.NotIn: "not in", ast.And: "and", ast.Or: "or"}


@dataclass
class Mutant:
    file: str
    line: int
    col: int
    change: str
    source: str  # the original line, stripped
    outcome: str = ""  # killed | survived | timeout | equivalent
    seconds: float = 0.0


class _Mutator(ast.NodeTransformer):
    """Walks a module in a fixed order; numbers each mutation point; applies the ``target``-th."""

    def __init__(self, target: int = -1):
        self.target, self.points = target, []

    def _point(self, node, change: str) -> bool:
        self.points.append((node.lineno, node.col_offset, change))
        return len(self.points) - 1 == self.target

    def visit_Raise(self, node):
        return node

    def visit_Call(self, node):  # what is only shown to a person: a progress bar, a warning
        f = node.func
        shown = (isinstance(f, ast.Name) and f.id == "tqdm") or (isinstance(f, ast.Attribute) and isinstance(
            f.value, ast.Name) and (f.value.id == "bar" or (f.value.id, f.attr) == ("warnings", "warn")))
        return node if shown else self.generic_visit(node)

    def visit_JoinedStr(self, node):
        return node

    def visit_AnnAssign(self, node):  # the annotation is not behaviour; the value is
        if node.value is not None:
            node.value = self.visit(node.value)
        return node

    def visit_FunctionDef(self, node):  # its annotations are not behaviour; its defaults and body are
        node.decorator_list = [self.visit(d) for d in node.decorator_list]
        node.args.defaults = [self.visit(d) for d in node.args.defaults]
        node.args.kw_defaults = [d if d is None else self.visit(d) for d in node.args.kw_defaults]
        node.body = [self.visit(s) for s in node.body]
        return node

    def _swap_op(self, node, swaps: dict, suffix: str = ""):
        """Visit ``node``'s children, then offer its operator swapped (``+ -> -``) as a mutation point."""
        self.generic_visit(node)
        new = swaps.get(type(node.op))
        if new and self._point(node, f"{_SYMBOL[type(node.op)]}{suffix} -> {_SYMBOL[new]}{suffix}"):
            node.op = new()
        return node

    def visit_BinOp(self, node):
        return self._swap_op(node, _BIN)

    def visit_AugAssign(self, node):
        return self._swap_op(node, _BIN, suffix="=")

    def visit_BoolOp(self, node):
        return self._swap_op(node, _BOOL)

    def visit_Compare(self, node):
        self.generic_visit(node)
        for k, op in enumerate(node.ops):
            new = _CMP[type(op)]
            if self._point(node, f"{_SYMBOL[type(op)]} -> {_SYMBOL[new]}"):
                node.ops[k] = new()
        return node

    def visit_UnaryOp(self, node):
        self.generic_visit(node)
        if isinstance(node.op, ast.USub) and isinstance(node.operand, ast.Constant):
            return node  # ``-1`` is a number literal, mutated as a number (to -2), as mutmut does
        name = {ast.Not: "not", ast.USub: "unary -"}.get(type(node.op))
        if name and self._point(node, f"{name} dropped"):
            return node.operand
        return node

    def visit_Constant(self, node):
        value = node.value
        if isinstance(value, bool):
            if self._point(node, f"{value} -> {not value}"):
                return ast.copy_location(ast.Constant(not value), node)
        elif isinstance(value, (int, float)) and not isinstance(value, complex):
            if self._point(node, f"{value!r} -> {value + 1!r}"):
                return ast.copy_location(ast.Constant(value + 1), node)
        return node


@functools.lru_cache(maxsize=None)
def _source(file: str) -> str:
    """Read once: every mutant of a run comes from the same source, even if the file is edited meanwhile."""
    return (ROOT / file).read_text()


def _parse(file: str) -> ast.Module:
    return ast.parse(_source(file), filename=file)


def mutants_of(file: str) -> list[Mutant]:
    mutator = _Mutator()
    mutator.visit(_parse(file))
    lines = _source(file).splitlines()
    # the same change twice on one line is told apart by its place: "2 -> 3 #1", "2 -> 3 #2" (by column)
    same = {}
    for line, col, change in mutator.points:
        same.setdefault((line, change), []).append(col)
    return [Mutant(file, line, col, change + (f" #{sorted(same[line, change]).index(col) + 1}"
                                              if len(same[line, change]) > 1 else ""), lines[line - 1].strip())
            for line, col, change in mutator.points]


def mutated_code(file: str, index: int):
    tree = _Mutator(index).visit(copy.deepcopy(_parse(file)))
    return compile(ast.fix_missing_locations(tree), str(ROOT / file), "exec")


class _Serve(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Import hook: the one mutated module comes from its code object, everything else as usual."""

    def __init__(self, name: str, file: str, code):
        self.name, self.file, self.code = name, file, code

    def find_spec(self, fullname, path, target=None):
        if fullname == self.name:
            return importlib.util.spec_from_file_location(fullname, ROOT / self.file, loader=self)
        return None

    def create_module(self, spec):
        return None

    def exec_module(self, module):
        exec(self.code, module.__dict__)


def _child(file: str, code, basetemp: Path, log: str) -> None:
    """In the forked child: serve the mutant, run the module's tests into ``log``, exit with pytest's code."""
    status = 3
    try:
        fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
        os.dup2(fd, 1), os.dup2(fd, 2)
        import pytest
        import torch

        torch.set_num_threads(1)
        if code is not None:
            sys.meta_path.insert(0, _Serve(file[:-3].replace("/", "."), file, code))
        # -n 0: in this child, where the import hook serves the mutant (xdist's workers would import the original)
        status = pytest.main(["-x", "-q", "-n", "0", "-p", "no:cacheprovider", f"--basetemp={basetemp}", *TESTS[file]])
    finally:
        os._exit(int(status))


def _start(file: str, code, basetemp: Path, log: str = os.devnull) -> int:
    pid = os.fork()
    if pid == 0:
        _child(file, code, basetemp, log)
    return pid


def _load_equivalents() -> set[tuple[str, str, str]]:
    """``file | the line, stripped | change | why`` per line of ``EQUIVALENTS`` (``#`` starts a comment line)."""
    out = set()
    for row in EQUIVALENTS.read_text().splitlines() if EQUIVALENTS.exists() else ():
        parts = row.split(" | ")
        if row.strip() and not row.startswith("#"):
            if len(parts) < 4:
                raise SystemExit(f"{EQUIVALENTS}: {row!r} is not 'file | line | change | why'")
            out.add((parts[0], " | ".join(parts[1:-2]), parts[-2]))
    return out


def _is_equivalent(m: Mutant, equivalents: set) -> bool:
    return (m.file, m.source, m.change) in equivalents


def run(files: list[str], workers: int, out: Path) -> dict:
    from tqdm import tqdm

    equivalents = _load_equivalents()
    tmp = Path(os.environ.get("TMPDIR", "/tmp")) / f"intersad-mutation-{os.getpid()}"
    started = time.time()
    baseline = {}
    for file in files:  # the unmutated tests must pass, and their time sets the timeout
        t0 = time.time()
        log = tmp / f"baseline-{Path(file).stem}.log"
        log.parent.mkdir(parents=True, exist_ok=True)
        _, status = os.waitpid(_start(file, None, tmp / "baseline", str(log)), 0)
        baseline[file] = time.time() - t0
        if os.waitstatus_to_exitcode(status) != 0:
            raise SystemExit(f"the tests of {file} ({' '.join(TESTS[file])}) fail without any mutant; "
                             f"their output: {log}")
    queue = []
    for file in files:
        for index, m in enumerate(mutants_of(file)):
            if _is_equivalent(m, equivalents):
                m.outcome = "equivalent"
            queue.append((file, index, m))
    todo = [q for q in queue if not q[2].outcome]
    running: dict[int, tuple] = {}
    bar = tqdm(total=len(todo), desc="mutants", unit="mutant")
    counts = {"killed": 0, "survived": 0, "timeout": 0}
    while todo or running:
        while todo and len(running) < workers:
            file, index, m = todo.pop(0)
            basetemp = tmp / f"m{index}-{Path(file).stem}"
            pid = _start(file, mutated_code(file, index), basetemp)
            running[pid] = (m, time.time(), max(60.0, 3 * baseline[file]), basetemp)
        pid, status = os.waitpid(-1, os.WNOHANG)
        now = time.time()
        if pid == 0:
            for pid, (m, t0, limit, basetemp) in list(running.items()):
                if now - t0 > limit:
                    os.kill(pid, 9)
                    os.waitpid(pid, 0)
                    shutil.rmtree(basetemp, ignore_errors=True)
                    m.outcome, m.seconds = "timeout", now - t0
                    del running[pid]
                    counts["timeout"] += 1
                    bar.update()
            time.sleep(0.05)
            continue
        m, t0, _, basetemp = running.pop(pid)
        shutil.rmtree(basetemp, ignore_errors=True)
        m.outcome = "survived" if os.waitstatus_to_exitcode(status) == 0 else "killed"
        m.seconds = now - t0
        counts[m.outcome] += 1
        bar.update()
        bar.set_postfix(counts)
    bar.close()
    mutants = [m for _, _, m in queue]
    summary = {}
    for file in files + ["all"]:
        ms = [m for m in mutants if file in ("all", m.file)]
        n = {k: sum(m.outcome == k for m in ms) for k in ("killed", "timeout", "survived", "equivalent")}
        judged = n["killed"] + n["timeout"] + n["survived"]
        summary[file] = {"mutants": len(ms), **n,
                         "score": round((n["killed"] + n["timeout"]) / judged, 4) if judged else None}
    result = {"wall_s": round(time.time() - started, 1), "workers": workers, "load_avg": os.getloadavg(),
              "baseline_s": {f: round(s, 1) for f, s in baseline.items()}, "summary": summary,
              "mutants": [asdict(m) for m in mutants]}
    out.write_text(json.dumps(result, indent=1))
    shutil.rmtree(tmp, ignore_errors=True)
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("files", nargs="*", default=list(TESTS), help="modules to mutate (default: the core modules)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, default=Path("mutation.json"))
    parser.add_argument("--list", action="store_true", help="print the mutants and exit")
    args = parser.parse_args()
    unknown = [f for f in args.files if f not in TESTS]
    if unknown:
        parser.error(f"files: {unknown} have no test files in TESTS; known: {sorted(TESTS)}")
    if args.list:
        for file in args.files:
            for m in mutants_of(file):
                print(f"{m.file}:{m.line}:{m.col}: {m.change:<16} {m.source}")
        return
    os.chdir(ROOT)
    sys.path.insert(0, str(ROOT))
    for name in PRELOAD:
        importlib.import_module(name)
    result = run(args.files, args.workers, args.out)
    print(f"{'module':<24} {'mutants':>7} {'killed':>6} {'timeout':>7} {'survived':>8} {'equiv.':>6} {'score':>6}")
    for file, s in result["summary"].items():
        print(f"{file:<24} {s['mutants']:>7} {s['killed']:>6} {s['timeout']:>7} {s['survived']:>8} "
              f"{s['equivalent']:>6} {s['score'] if s['score'] is not None else '-':>6}")
    print(f"wall time {result['wall_s']:.0f} s with {args.workers} workers; the whole result: {args.out}")
    for m in result["mutants"]:
        if m["outcome"] == "survived":
            print(f"survived {m['file']}:{m['line']}: {m['change']:<16} {m['source']}")


if __name__ == "__main__":
    main()
