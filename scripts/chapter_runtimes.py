"""Time chapters as plain scripts and record the wall times in a JSON file.

    python scripts/chapter_runtimes.py 03 04 --mode default --mode quick \
        --out results/chapter_runtimes_amd.json

Each run: ``python chapters/NN_*.py`` in the repository root with ``TRIVLA_OUT`` a fresh empty
directory (as from a fresh clone: every dataset a chapter needs is made again; the shipped
``checkpoints/`` are read), ``MPLBACKEND=Agg``, ``TRIVLA_QUICK=1`` in quick mode. The record holds,
per chapter and mode, the wall time, the CPU time of the chapter and every process it started
(user + system: the work, which a shared machine does not inflate as it does the wall time), the
exit status, the command and the environment that
matters (threads, load average before and after), and the machine. Entries merge into an
existing file, so chapters can be timed one at a time.
"""

import argparse
import datetime
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def time_chapter(chapter: Path, mode: str, timeout: int) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("TRIVLA_QUICK", "TRIVLA_RETRAIN", "TRIVLA_OUT")}
    env.update(MPLBACKEND="Agg", PYTHONPATH=str(ROOT))
    env.setdefault("OMP_NUM_THREADS", "1")
    env.setdefault("MUJOCO_GL", "egl")
    if mode == "quick":
        env["TRIVLA_QUICK"] = "1"
    with tempfile.TemporaryDirectory(prefix=f"ch_{chapter.stem[:3]}_{mode}_") as out:
        env["TRIVLA_OUT"] = out
        load_before = os.getloadavg()
        usage0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.time()
        try:
            r = subprocess.run([sys.executable, str(chapter)], cwd=ROOT, env=env, capture_output=True, text=True,
                               timeout=timeout)  # fmt: skip
            rc, tail = r.returncode, (r.stdout + r.stderr)[-1500:]
        except subprocess.TimeoutExpired:
            rc, tail = 124, f"timed out after {timeout} s"
        wall = time.time() - t0
        usage1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (usage1.ru_utime - usage0.ru_utime) + (usage1.ru_stime - usage0.ru_stime)
    return {
        "wall_s": round(wall, 1),
        "cpu_s": round(cpu, 1),
        "rc": rc,
        "command": f"{'TRIVLA_QUICK=1 ' if mode == 'quick' else ''}TRIVLA_OUT=<empty dir> "
        f"OMP_NUM_THREADS={env['OMP_NUM_THREADS']} python chapters/{chapter.name}",
        "loadavg_before": [round(x, 2) for x in load_before],
        "loadavg_after": [round(x, 2) for x in os.getloadavg()],
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "tail": tail if rc else tail[-300:],
    }


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("chapters", nargs="+", help="chapter prefixes, e.g. 03 01b")
    p.add_argument("--mode", action="append", choices=("default", "quick"), help="default and/or quick")
    p.add_argument("--out", type=Path, default=ROOT / "results" / "chapter_runtimes_amd.json")
    p.add_argument("--timeout", type=int, default=1800)
    a = p.parse_args(argv)
    from trivla_min.core.record import read_record, write_record

    record = read_record(a.out, "chapter_runtimes")["figures"] if a.out.exists() else {}
    from trivla_min.core.machine import machine_info

    m = machine_info()  # the same fields every record's provenance holds
    record["machine"] = {"cpu": m.get("cpu", platform.processor() or "unknown"), "cores": m["cpu_count"],
                         "python": m["python"]}  # fmt: skip
    record["threads"] = "one torch thread (chapter_setup), OMP_NUM_THREADS=1"
    record["how"] = (
        "wall and CPU time (user + system, the chapter and every process it started) of "
        "`python chapters/NN_*.py` with TRIVLA_OUT an empty directory (as from a fresh clone; the "
        "shipped checkpoints/ read), by scripts/chapter_runtimes.py; the machine was shared "
        "with other jobs (load averages per entry), so wall times are upper bounds and CPU time is the "
        "work an idle 2-core machine does in about that wall time (less where two workers run)"
    )
    runs = record.setdefault("chapters", {})
    command = "python scripts/chapter_runtimes.py " + " ".join(argv if argv is not None else sys.argv[1:])
    for prefix in a.chapters:
        (chapter,) = sorted((ROOT / "chapters").glob(f"{prefix}_*.py"))
        for mode in a.mode or ["default"]:
            entry = time_chapter(chapter, mode, a.timeout)
            runs.setdefault(chapter.stem, {})[mode] = entry
            load = f"{entry['loadavg_before'][0]:.1f}->{entry['loadavg_after'][0]:.1f}"
            print(f"{chapter.stem:<36} {mode:<8} wall {entry['wall_s']:7.1f} s  cpu {entry['cpu_s']:7.1f} s  "
                  f"rc {entry['rc']}  load {load}", flush=True)  # fmt: skip
            write_record(a.out, "chapter_runtimes", record, command=command, threads=1)  # atomic, after each


if __name__ == "__main__":
    main()
