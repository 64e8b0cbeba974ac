"""InterSAD-T and the random-probing baselines on a defect set (unseen or single-part), one recipe run per body.

    python benchmarks/unseen_defects.py --root runs/unseen -- train.seeds=4          # every defect, full protocol
    python benchmarks/unseen_defects.py --set single_part --root runs/single -- train.seeds=4
    python benchmarks/unseen_defects.py --root /tmp/unseen --defects weak_back_actuators_cheetah \
        damped_knees_walker -- preset=smoke                                          # overrides after --

For each body of the set (``components.registry.DEFECT_SETS``, ``--set``, default unseen) this runs, in turn,

    python recipes/intersad_t.py body=<body> 'test.defects=[<its defects>]' baselines.ddpg=false \
        baselines.paper_loop=false run_dir=<root>/<body> [overrides]

(the method as tuned on the thick defects and normal fleets: nothing about the defect is changed,
and the probes are trained once per body and tested on each of its defects), reads the run's
``results.json`` (``runs`` -> defect -> ``methods`` -> row -> ``roc_auc_mean``) and prints a markdown
table of InterSAD-T, RS-selected, the best RS row and every RS row per defect, with their means. The
last line is a JSON object. A run directory that already holds ``results.json`` is read, not run
again (``--rerun`` to run it anyway); an interrupted run resumes from its checkpoints when given
the same ``--root``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from components.registry import DEFECT_SETS  # noqa: E402

RS_ROWS = ("RS-iForest", "RS-LOF", "RS-OCSVM")
ROWS = ("InterSAD-T", "RS-selected")


def command(body: str, names: list[str], run_dir: Path, overrides: list[str]) -> list[str]:
    return [sys.executable, str(REPO / "recipes" / "intersad_t.py"), f"body={body}",
            f"test.defects=[{','.join(names)}]", "baselines.ddpg=false", "baselines.paper_loop=false",
            f"run_dir={run_dir}", *overrides]


def read_rows(results_json: Path) -> dict:
    """``{defect: {method: roc_auc_mean}}`` of a finished run."""
    runs = json.loads(results_json.read_text())["runs"]
    return {r["defect"]: {name: float(m["roc_auc_mean"]) for name, m in r["methods"].items()} for r in runs}


def table(rows: dict) -> str:
    def cell(v):
        return "-" if v is None else f"{v:.3f}"

    lines = ["| defect | body | " + " | ".join(ROWS) + " | best RS | " + " | ".join(RS_ROWS) + " |",
             "|---|---|" + "---|" * (len(ROWS) + 1 + len(RS_ROWS))]
    for name, r in rows.items():
        best = r["best_rs"]
        lines.append(f"| {name} | {r['body']} | " + " | ".join(cell(r["auc"].get(k)) for k in ROWS)
                     + f" | {'-' if best is None else f'{best[1]:.3f} ({best[0]})'} | "
                     + " | ".join(cell(r["auc"].get(k)) for k in RS_ROWS) + " |")
    means = {k: [r["auc"][k] for r in rows.values() if k in r["auc"]] for k in ROWS + RS_ROWS}
    best = [r["best_rs"][1] for r in rows.values() if r["best_rs"]]
    lines.append("| **mean** | | " + " | ".join(cell(sum(v) / len(v) if v else None) for v in (means[k] for k in ROWS))
                 + f" | {cell(sum(best) / len(best) if best else None)} | "
                 + " | ".join(cell(sum(v) / len(v) if v else None) for v in (means[k] for k in RS_ROWS)) + " |")
    return "\n".join(lines)


def main(argv=None) -> dict:
    argv = sys.argv[1:] if argv is None else list(argv)
    overrides = argv[argv.index("--") + 1:] if "--" in argv else []
    argv = argv[:argv.index("--")] if "--" in argv else argv
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--root", required=True, help="run directories go to ROOT/<body>")
    parser.add_argument("--set", default="unseen", choices=sorted(DEFECT_SETS), help="the defect set (default: unseen)")
    parser.add_argument("--defects", nargs="*", default=None, help="names in the set (default: all)")
    parser.add_argument("--rerun", action="store_true", help="run again where ROOT/<body>/results.json exists")
    args = parser.parse_args(argv)
    chosen = DEFECT_SETS[args.set]
    names = list(chosen) if not args.defects else args.defects
    unknown = [n for n in names if n not in chosen]
    if unknown:
        parser.error(f"unknown defects {unknown} of --set {args.set}; known: {sorted(chosen)}")
    by_body: dict[str, list[str]] = {}
    for name in names:
        by_body.setdefault(chosen[name][0], []).append(name)

    root = Path(args.root)
    rows = {}
    for body, defects in by_body.items():
        run_dir = root / body
        results = run_dir / "results.json"
        cmd = command(body, defects, run_dir, overrides)
        if args.rerun or not results.exists():
            print("$", " ".join(cmd), flush=True)
            start = time.perf_counter()
            done = subprocess.run(cmd, cwd=REPO)
            if done.returncode != 0:
                raise SystemExit(f"{body}: the recipe exited with {done.returncode} (see {run_dir})")
            print(f"{body}: {time.perf_counter() - start:.0f} s", flush=True)
        measured = read_rows(results)
        for name in defects:
            auc = measured[name]
            rs = {k: v for k, v in auc.items() if k in RS_ROWS}
            best = max(rs.items(), key=lambda kv: kv[1]) if rs else None
            rows[name] = dict(body=body, auc=auc, best_rs=best, run_dir=str(run_dir))
    print()
    print(table(rows))
    out = {name: dict(body=r["body"], intersad_t=r["auc"].get("InterSAD-T"), rs_selected=r["auc"].get("RS-selected"),
                      best_rs=None if r["best_rs"] is None else r["best_rs"][1],
                      best_rs_row=None if r["best_rs"] is None else r["best_rs"][0],
                      rs={k: r["auc"][k] for k in RS_ROWS if k in r["auc"]}, run_dir=r["run_dir"])
           for name, r in rows.items()}
    print(json.dumps(dict(overrides=overrides, defects=out)))
    return out


if __name__ == "__main__":
    main()
