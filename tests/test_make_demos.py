import math
import os
import random
import signal
import subprocess
import sys
import time

import pytest

from data_tools import make_demos
from trivla_min.data import dataset as ds


def test_bad_arguments_are_clear_errors(tmp_path, capsys):
    out = str(tmp_path / "d")
    assert make_demos.main(["--tasks", "reach,opn-drawer", "--episodes-per-task", "1", "--out", out]) == 2
    assert "unknown task 'opn-drawer'" in capsys.readouterr().err
    assert make_demos.main(["--suite", "mt11", "--episodes-per-task", "1", "--out", out]) == 2
    assert "unknown suite" in capsys.readouterr().err
    assert make_demos.main(["--tasks", "reach", "--episodes-per-task", "1", "--out", out, "--image-size", "65"]) == 2
    assert "unsupported image size 65" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()


def test_rerun_with_other_settings_is_refused(tiny_dataset):
    with pytest.raises(SystemExit, match="other settings.*episodes_per_task"):
        make_demos.main(["--tasks", "reach,button-press-topdown", "--episodes-per-task", "3",
                         "--out", str(tiny_dataset), "--workers", "1"])  # fmt: skip


def test_rerun_of_a_complete_dataset_does_nothing(tiny_dataset, capsys):
    before = {p: p.stat().st_mtime_ns for p in tiny_dataset.rglob("*.npy")}
    rc = make_demos.main(["--tasks", "reach,button-press-topdown", "--episodes-per-task", "2",
                          "--out", str(tiny_dataset), "--workers", "1"])  # fmt: skip
    assert rc == 0 and "4/4 episodes already complete" in capsys.readouterr().out
    assert before == {p: p.stat().st_mtime_ns for p in tiny_dataset.rglob("*.npy")}


@pytest.mark.slow
def test_resume_after_a_real_kill(tmp_path):
    """SIGKILL the whole generation (main process and workers) at a random moment after the
    first episode lands, rerun the same command: the dataset completes, intact, with exactly the
    episodes asked for, and the episodes finished before the kill are kept as they were."""
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "data_tools.make_demos", "--tasks", "reach", "--episodes-per-task", "4",
           "--out", str(out), "--workers", "2"]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 120
    while time.time() < deadline and not list(out.glob("episodes/*/*/episode.json")):
        time.sleep(0.05)
    time.sleep(random.Random(os.getpid()).uniform(0.0, 1.5))
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    kept = {p.parent.name: p.stat().st_ino for p in out.glob("episodes/*/*/episode.json")}
    assert kept, "no episode was complete before the kill"
    assert not (out / "index.json").exists() or len(kept) == 4

    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    index = ds.verify(out, checksums=True)
    assert index["num_episodes"] == 4
    assert sorted(e["slot"] for e in index["episodes"]) == [0, 1, 2, 3]
    assert not any((out / ".staging").glob("*"))
    for slot, ino in kept.items():
        assert (out / "episodes" / "reach" / slot / "episode.json").stat().st_ino == ino


def test_worker_pools_start_from_a_plain_script(tmp_path):
    """Chapters are plain scripts with no ``if __name__ == "__main__"`` guard; spawned workers must
    not re-run them (multiprocessing's bootstrapping error), for demos and evaluation alike."""
    script = tmp_path / "chapter_like.py"
    script.write_text(
        "import math\n"
        "from trivla_min.core.utils import spawn_pool\n"
        "with spawn_pool(2) as pool:\n"
        "    print(sum(pool.map(math.isqrt, range(100))))\n"
    )
    r = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == str(sum(math.isqrt(i) for i in range(100)))


def test_chapter_dataset_is_made_once_found_after_and_overridable(tmp_path, monkeypatch, capsys):
    monkeypatch.delenv("TRIVLA_DATA", raising=False)
    data = make_demos.chapter_dataset("reach", 1, tmp_path, workers=1)
    assert data == tmp_path / "demos_reach_e1" and (data / "index.json").is_file()
    capsys.readouterr()
    assert make_demos.chapter_dataset(["reach"], 1, tmp_path, workers=1) == data  # found: nothing generated
    assert "generating 0" in capsys.readouterr().out
    monkeypatch.setenv("TRIVLA_DATA", str(data))
    assert make_demos.chapter_dataset("mt10", 10, tmp_path / "elsewhere") == data  # the reader's own dataset
    monkeypatch.setenv("TRIVLA_DATA", str(tmp_path / "missing"))
    with pytest.raises(SystemExit, match="not a complete dataset"):
        make_demos.chapter_dataset("reach", 1, tmp_path)
