#!/usr/bin/env python3
"""One markdown table from several `rth-eval --json` reports: successes per task,
the total with its 95 % Wilson interval, and for runs with an operator the
interventions and steered steps per episode. Reports may be gzip-compressed
(`.json.gz`, as loadtest/results/ keeps them).

    .venv/bin/python loadtest/compare-evals.py NAME=REPORT.json[.gz] [NAME=REPORT.json[.gz] ...]
"""

import sys

from rth_client.evaluate import read_report, wilson_interval
from rth_client.sim import TASKS


def row(name: str, report: dict) -> str:
    by_task = {r["task"]: r for r in report["summary"]}
    cells = [str(by_task[t]["successes"]) if t in by_task else "–" for t in TASKS]
    wins = sum(r["successes"] for r in report["summary"])
    n = sum(r["episodes"] for r in report["summary"])
    lo, hi = wilson_interval(wins, n)
    operated = [e for e in report["episodes"] if e.get("interventions") is not None]
    per_episode = ""
    if operated:
        interventions = sum(e["interventions"] for e in operated) / len(operated)
        steered = sum(e["corrected_steps"] for e in operated) / len(operated)
        per_episode = f"{interventions:.2f} / {steered:.1f}"
    return f"| {name} | " + " | ".join(cells) + f" | **{wins}/{n} ({100 * wins / n:.1f} %)** | {100 * lo:.1f}–{100 * hi:.1f} % | {per_episode} |"


def main(argv: list[str]) -> int:
    if not argv or any("=" not in a for a in argv):
        print(__doc__.strip(), file=sys.stderr)
        return 2
    kinds = [t.split()[0] if TASKS[t] != "near" else "near" for t in TASKS]
    print("| run | " + " | ".join(kinds) + " | total | 95 % Wilson | interventions / steered steps per episode |")
    print("|---|" + "---:|" * len(TASKS) + "---:|---|---:|")
    for arg in argv:
        name, path = arg.split("=", 1)
        print(row(name, read_report(path)))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
