"""The tree stays ruff-clean and free of generated files (CI enforces what the README promises)."""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def _ruff() -> list[str]:
    exe = shutil.which("ruff", path=str(Path(sys.executable).parent)) or shutil.which("ruff")
    if exe is None:
        pytest.fail("ruff is not installed (pip install -e '.[dev]')")
    return [exe]


def test_ruff_check_is_clean():
    r = subprocess.run([*_ruff(), "check", "."], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


def test_ruff_format_is_clean():
    r = subprocess.run([*_ruff(), "format", "--check", "."], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


def test_no_notebooks_or_generated_artefacts_tracked():
    r = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip("not a git checkout")
    files = r.stdout.split()
    # the one exception: checkpoints/, every file of which its MANIFEST.json lists (checked below)
    shipped = [f for f in files if f.startswith("checkpoints/")]
    files = [f for f in files if not f.startswith("checkpoints/")]
    bad = [f for f in files if f.endswith((".ipynb", ".rrd", ".safetensors", ".npy", ".mp4", ".viser"))]
    assert not bad, f"generated files are tracked: {bad}"
    big = [f for f in files if (ROOT / f).is_file() and (ROOT / f).stat().st_size > 300_000]
    assert not big, f"files over 300 kB are tracked: {big}"
    if shipped:
        import json

        manifest = json.loads((ROOT / "checkpoints" / "MANIFEST.json").read_text())
        listed = {f"checkpoints/{n}/{f}" for n, e in manifest["checkpoints"].items() for f in e["files"]}
        assert set(shipped) - {"checkpoints/MANIFEST.json"} <= listed, "tracked files the manifest does not list"
        total = sum((ROOT / f).stat().st_size for f in shipped)
        assert total <= 40 * 2**20, f"checkpoints/ holds {total / 2**20:.1f} MiB, over 40 MiB"


JUPYTER_PACKAGES = ("jupyter", "jupytext", "nbconvert", "nbformat", "ipykernel", "notebook", "jupyterlab", "nbclient",
                    "jupyter_core", "jupyter_client")  # fmt: skip


def test_jupyter_free():
    """The user asked for a Jupyter-free, nbformat-less repository: no notebook package in any
    dependency list or setup script, no jupytext config, and no code importing one."""
    import re
    import tomllib

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    deps = list(project.get("dependencies", []))
    for extra in project.get("optional-dependencies", {}).values():
        deps += extra
    names = {re.split(r"[<>=!~\[; ]", d, maxsplit=1)[0].lower() for d in deps}
    assert not names & set(JUPYTER_PACKAGES), f"notebook packages in pyproject.toml: {names & set(JUPYTER_PACKAGES)}"
    for script in [*(ROOT / "scripts").glob("*.sh"), ROOT / ".ci" / "run"]:
        if script.is_file():
            text = script.read_text()
            hits = [p for p in JUPYTER_PACKAGES if re.search(rf"\b(pip|install)\b.*\b{p}\b", text)]
            assert not hits, f"{script.name} installs {hits}"
    assert not (ROOT / "jupytext.toml").exists()
    # IPython alone is not Jupyter (no kernel, no notebook format): the chapters show figures
    # inline when an editor's IPython shell runs them, and tests/ipython_cells.py runs them so
    pattern = re.compile(rf"^\s*(import|from)\s+({'|'.join(JUPYTER_PACKAGES)})\b", re.M)
    for folder in ("trivla_min", "data_tools", "chapters", "figures", "tests", "scripts"):
        for f in (ROOT / folder).rglob("*.py"):
            assert not pattern.search(f.read_text(encoding="utf-8")), (
                f"{f.relative_to(ROOT)} imports a notebook package"
            )


def test_installed_environment_is_jupyter_free():
    """What ``pip show`` would list: no notebook package installed beside the project (IPython,
    the chapters' test shell, brings none)."""
    import importlib.metadata as md

    installed = {(d.metadata["Name"] or "").lower().replace("-", "_") for d in md.distributions()}
    hits = installed & {p.replace("-", "_") for p in JUPYTER_PACKAGES}
    assert not hits, f"notebook packages installed: {sorted(hits)}"
