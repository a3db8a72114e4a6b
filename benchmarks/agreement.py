"""Agreement study: the compiled kernel against the scipy reference at tight tolerance.

For the paper's table laws and a seeded corpus of random trees from its initialiser, on
one preset: the kernel's Γ1 (rtol 1e-6) against the reference's (DOP853, rtol 1e-10,
atol 1e-12). Every disagreement above 1e-3 is re-run with the reference at rtol 1e-9 and
1e-11 to show whether the reference itself moves by as much (an ill-conditioned law:
chaotic, or oscillations killed down to the integrator's tolerance). Also checked:
penalty decisions, and NSGA-II's order by Γ1 (swaps only between laws closer than 1e-3).

One JSON line per law goes to ``--out`` as it is computed, so a long study can be read
while it runs; the summary is printed at the end.

    python benchmarks/agreement.py --preset examples/sync.toml --random 200 --out sync.jsonl
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import replace

from crystalbox import evaluate, load_config
from crystalbox.corpus import random_laws, table_laws
from workers.fast import FastEvaluator


def _reference(problem, law, rtol: float, atol: float):
    tight = replace(problem, simulation=replace(problem.simulation, rtol=rtol, atol=atol))
    return evaluate(tight, law, flag_quenching=False)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="examples/sync.toml")
    parser.add_argument("--random", type=int, default=200)
    parser.add_argument("--seed", type=int, default=3464542173339676227)
    parser.add_argument("--out", default="agreement.jsonl")
    args = parser.parse_args()

    problem = load_config(args.preset).problem
    fast_evaluator = FastEvaluator(problem)
    tables = table_laws(problem.primitives)
    laws = tables + random_laws(problem.primitives, args.random, seed=args.seed)
    records = []
    with open(args.out, "w") as out:
        for index, law in enumerate(laws):
            fast = fast_evaluator.evaluate(law)
            reference = _reference(problem, law, 1e-10, 1e-12)
            record = {
                "law": str(law), "table": index < len(tables), "fast": fast.costs[0], "reference": reference.costs[0],
                "fast_penalty": fast.penalty, "reference_penalty": reference.penalty, "flags": list(fast.flags),
            }
            if reference.penalty == "max_steps" and fast.penalty is None:
                # the step budget is tolerance-dependent: see whether a larger one settles it
                generous = replace(problem, simulation=replace(problem.simulation, max_steps=10 * problem.simulation.max_steps))
                rerun = _reference(generous, law, 1e-10, 1e-12)
                record["reference_10x_steps"] = rerun.costs[0]
                record["reference_10x_steps_penalty"] = rerun.penalty
            if reference.penalty is None and fast.penalty is None and abs(fast.costs[0] - reference.costs[0]) > 1e-3:
                record["reference_rtol_1e-9"] = _reference(problem, law, 1e-9, 1e-11).costs[0]
                record["reference_rtol_1e-11"] = _reference(problem, law, 1e-11, 1e-13).costs[0]
            records.append(record)
            out.write(json.dumps(record) + "\n")
            out.flush()

    penalties_agree = sum((r["fast_penalty"] is None) == (r["reference_penalty"] is None) for r in records)
    finite = [r for r in records if r["reference_penalty"] is None and r["fast_penalty"] is None]
    close = [r for r in finite if abs(r["fast"] - r["reference"]) <= 1e-3]
    random_finite = [r for r in finite if not r["table"]]
    random_close = [r for r in random_finite if abs(r["fast"] - r["reference"]) <= 1e-3]
    table_close = all(abs(r["fast"] - r["reference"]) <= 1e-3 for r in finite if r["table"])
    swaps = 0
    for i, a in enumerate(finite):
        for b in finite[i + 1 :]:
            if abs(a["reference"] - b["reference"]) >= 1e-3 and (a["fast"] < b["fast"]) != (a["reference"] < b["reference"]):
                swaps += 1
    print(f"{args.preset}: {len(records)} laws ({len(tables)} from the tables), {len(finite)} finite")
    print(f"  penalty decisions agree: {penalties_agree}/{len(records)}")
    print(f"  table laws within 1e-3: {table_close}")
    print(f"  random finite laws within 1e-3: {len(random_close)}/{len(random_finite)}"
          f" ({100 * len(random_close) / max(len(random_finite), 1):.1f} %)")
    print(f"  all finite within 1e-3: {len(close)}/{len(finite)}")
    print(f"  NSGA-II order swaps between laws >= 1e-3 apart: {swaps}")
    for r in finite:
        if abs(r["fast"] - r["reference"]) > 1e-3:
            moved = abs(r["reference_rtol_1e-9"] - r["reference_rtol_1e-11"])
            print(f"  disagreement {r['law']}: fast {r['fast']:.6f}, reference {r['reference']:.6f};"
                  f" reference moves by {moved:.2e} between rtol 1e-9 and 1e-11; flags {r['flags']}")
    if not math.isfinite(sum(r["fast"] for r in records)):
        print("  warning: non-finite costs in the study")


if __name__ == "__main__":
    main()
