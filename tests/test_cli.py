import subprocess
import sys

from trivla_min import bench, cli


def test_help_lists_commands(capsys):
    assert cli.main(["--help"]) == 0
    out = capsys.readouterr().out
    assert "make-demos" in out and "eval" in out


def test_unknown_command_and_benchmark(capsys):
    assert cli.main(["frobnicate"]) == 2
    assert "unknown command 'frobnicate'" in capsys.readouterr().err
    assert bench.main(["nope"]) == 2
    assert "unknown benchmark 'nope'" in capsys.readouterr().err


def test_console_script_is_installed():
    r = subprocess.run([sys.executable, "-m", "trivla_min.cli", "inspect", "/nonexistent"], capture_output=True,
                       text=True, timeout=120)  # fmt: skip
    assert r.returncode == 1 and "does not exist" in r.stderr


def test_render_benchmark_ends_with_a_json_line():
    import json

    r = subprocess.run([sys.executable, "-m", "trivla_min.bench", "render", "--steps", "8", "--skip-generation"],
                       capture_output=True, text=True, timeout=300)  # fmt: skip
    assert r.returncode == 0, r.stderr
    figures = json.loads(r.stdout.strip().splitlines()[-1])
    assert figures["bench"] == "render" and figures["layer_ms"]["p50_ms"] > 0 and figures["speedup_p50"] > 0
