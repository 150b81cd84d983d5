"""A result record from an evaluation directory that was run without ``--record``.

    python scripts/record_eval_dir.py RUN/eval_mt10_e25_s0_T5 --record results/NAME.json \
        --command "the command that ran the evaluation" --commit SHA --load 3.9 --date 2026-12-17T10:50:00Z

``trivla-min ablation`` evaluates every row into ``RUN/eval_*`` (results.json, episodes.jsonl)
without writing records; this writes the same record ``trivla-min eval --record`` would, with the
provenance of the evaluation (the command, commit, load and date given here, since they are not
those of this script's run) and a note saying it was written afterwards.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from trivla_min.core.utils import atomic_write_json, read_json
from trivla_min.experiments.evaluate import eval_record


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("eval_dir", type=Path, help="a directory with results.json and episodes.jsonl")
    p.add_argument("--record", type=Path, required=True)
    p.add_argument("--command", required=True, help="the command that ran the evaluation")
    p.add_argument("--commit", required=True, help="the commit the evaluation ran at")
    p.add_argument("--load", type=float, required=True, help="1-minute load average while it ran")
    p.add_argument("--date", required=True, help="when it ran (ISO 8601, UTC)")
    p.add_argument("--note", default="", help="anything else a reader needs (demonstrations, workers)")
    a = p.parse_args(argv)
    res = read_json(a.eval_dir / "results.json", what="evaluation results")
    lines = (a.eval_dir / "episodes.jsonl").read_text().splitlines()
    episodes = [json.loads(line) for line in lines if line.strip()]
    summary = {k: res[k] for k in res if k != "meta"}
    eval_record(a.record, res["meta"], summary, episodes, a.command, threads=1)
    rec = read_json(a.record, what="record")
    note = f"written from {a.eval_dir} by scripts/record_eval_dir.py. {a.note}".strip()
    rec["provenance"].update(commit=a.commit, dirty=False, load_average=[a.load] * 3, date=a.date, note=note)
    atomic_write_json(a.record, rec)
    print(f"wrote {a.record}: success {res['overall']['mean_over_tasks']:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
