"""Numbers in the docs come from result records: generated blocks match results/, records parse,
and python -m figures draws from results/ alone."""

from __future__ import annotations

import json

import pytest

from figures import results_tables as rt
from trivla_min.core.record import SCHEMA, read_record, write_record


def test_every_record_in_results_parses():
    files = sorted(rt.RESULTS.glob("*.json"))
    assert files, "results/ holds no records"
    for f in files:
        rec = read_record(f)
        assert rec["provenance"].get("command"), f"{f.name}: no command"
        assert rec["provenance"].get("machine"), f"{f.name}: no machine"


def test_generated_blocks_in_the_docs_match_the_records():
    stale = rt.stale_blocks()
    assert not stale, f"stale generated tables (run python -m figures --docs): {stale}"


def test_images_in_the_docs_are_current():
    """Every image README.md and docs/ show is in docs/img/, drawn by python -m figures from the
    records it was drawn from (the input hash in docs/img/manifest.json), or a screenshot whose
    command and date stand beside it."""
    from figures.doc_images import problems

    stale = problems(rt.RESULTS)
    assert not stale, "images in the docs are stale or unaccounted for:\n" + "\n".join(stale)


def test_a_stale_image_is_caught(tmp_path):
    """The input hash changes when a record the figure reads changes, appears or goes, and names the
    command that redraws it; it does not change for records the figure does not read (another
    experiment's), nor for a record rewritten with other whitespace."""
    import shutil

    from figures import doc_images as di

    fig = next(f for f in di.FIGURES if f.name == "table4.png")
    results, img = tmp_path / "results", tmp_path / "img"
    results.mkdir(), img.mkdir()
    for f in fig.inputs(rt.RESULTS):
        shutil.copy(f, results)
    first = di.fingerprint(fig, results)
    assert first == di.fingerprint(fig, rt.RESULTS)  # keyed by the name under results/, not the folder
    assert first["inputs"]["figures/table4.py"] and any(k.startswith("results/compare25_") for k in first["inputs"])
    prov = {"command": "trivla-min oracle ...", "machine": {"cpu": "c"}, "date": "d"}
    (results / "oracle_mt10.json").write_text(json.dumps({"schema": SCHEMA, "kind": "oracle", "provenance": prov,
                                                         "figures": {"success": 1.0}}))  # fmt: skip
    assert di.fingerprint(fig, results) == first
    name = sorted(results.glob("eval25_*.json"))[0]
    rec = json.loads(name.read_text())
    name.write_text(json.dumps(rec, indent=4))
    assert di.fingerprint(fig, results) == first

    shutil.copy(rt.ROOT / "docs" / "img" / fig.name, img / fig.name)
    di.write_manifest({fig.name: {"command": di.REDRAW, "drawn": "2026-12-20", **first}}, img / di.MANIFEST.name)
    assert not [p for p in di.problems(results, docs=[], img=img) if p.startswith(f"docs/img/{fig.name}")]
    rec["figures"]["episodes"][0]["success"] = not rec["figures"]["episodes"][0]["success"]
    name.write_text(json.dumps(rec))
    msg = [p for p in di.problems(results, docs=[], img=img) if p.startswith(f"docs/img/{fig.name}")]
    assert len(msg) == 1 and f"results/{name.name} (changed)" in msg[0] and "python -m figures --docs" in msg[0]
    name.unlink()  # a record the figure reads gone (a seed not run) also changes what it shows
    msg = [p for p in di.problems(results, docs=[], img=img) if p.startswith(f"docs/img/{fig.name}")]
    assert len(msg) == 1 and f"results/{name.name} (gone)" in msg[0]


def test_a_changed_script_makes_its_image_stale_and_redrawing_clears_it(tmp_path, monkeypatch):
    """Tamper a copy of the script that draws docs/img/table4.png: the image it drew no longer
    matches its recorded input hash, the check names the script; ``draw_docs`` (what
    ``python -m figures --docs`` runs) redraws it and the check passes again."""
    import shutil

    from figures import doc_images as di

    fig = next(f for f in di.FIGURES if f.name == "table4.png")
    root, img = tmp_path / "root", tmp_path / "img"
    for rel in fig.scripts:
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(di.ROOT / rel, root / rel)
    img.mkdir()
    shutil.copy(di.IMG / fig.name, img / fig.name)
    shutil.copy(di.MANIFEST, img / di.MANIFEST.name)  # the manifest as committed: table4.png current
    monkeypatch.setattr(di, "ROOT", root)  # the scripts are hashed from the copies
    monkeypatch.setattr(di, "FIGURES", [fig])
    monkeypatch.setattr(di, "SCREENSHOTS", [])
    mine = lambda: [p for p in di.problems(rt.RESULTS, docs=[], img=img) if p.startswith("docs/img/table4.png")]  # noqa: E731
    assert not mine(), mine()
    with open(root / "figures" / "table4.py", "a", encoding="utf-8") as f:
        f.write("\n# a changed title, legend or colour\n")
    msg = mine()
    assert len(msg) == 1 and "is stale" in msg[0] and "figures/table4.py (changed)" in msg[0], msg
    assert "results/" not in msg[0].split("drawn on")[1].split(";")[0]  # only the script is named
    before = (img / fig.name).stat().st_mtime_ns
    assert di.draw_docs(rt.RESULTS, img=img) == [img / fig.name]
    assert (img / fig.name).stat().st_mtime_ns != before
    assert not mine(), mine()
    assert di.draw_docs(rt.RESULTS, img=img) == []  # current: not drawn again


def test_an_image_the_checks_do_not_know_is_reported(tmp_path):
    """A doc showing an image outside docs/img/, or a screenshot without its command and date."""
    from figures import doc_images as di

    doc = tmp_path / "X.md"
    doc.write_text("![a](figures/out/eval_mt10.png)\n\n![v](" + str(di.IMG / "viser.png") + ")\n")
    got = [p for p in di.problems(rt.RESULTS, docs=[doc]) if "X.md" in p]
    assert len(got) == 2 and "not in docs/img/" in got[0]
    assert "without its command (python figures/viewer_screenshots.py) and date" in got[1]


def test_a_changed_number_is_caught(tmp_path):
    """Regenerating replaces an edited number, so the staleness check cannot pass by accident."""
    row = {"available": True, "variant": "full", "threads": 1, "chunk_p50_ms": 30.0, "chunk_p90_ms": 33.0,
           "chunk_min_ms": 29.0, "parts_p50_ms": {"head": 8.0}}  # fmt: skip
    prov = {"command": "x", "machine": {"cpu": "c"}, "threads": 1, "load_average": [0.5], "date": "d"}
    rec = {"schema": SCHEMA, "kind": "bench_policy", "provenance": prov, "figures": {"results": [row]}}
    (tmp_path / "r.json").write_text(json.dumps(rec))
    good = rt.regenerate("<!-- results: bench_policy r -->\n\n<!-- /results -->", tmp_path)
    assert "30.0 / 33.0" in good
    assert rt.regenerate(good.replace("30.0 / 33.0", "25.0 / 33.0"), tmp_path) == good
    with pytest.raises(ValueError, match="unknown results generator"):
        rt.render("no_such_table r", tmp_path)
    with pytest.raises(FileNotFoundError, match="rerun its command with --record"):
        rt.render("bench_policy missing", tmp_path)


def test_record_roundtrip_and_refusals(tmp_path):
    p = write_record(tmp_path / "x.json", "eval", {"a": 1}, command="trivla-min eval ...")
    rec = read_record(p, "eval")
    assert rec["figures"] == {"a": 1} and rec["provenance"]["date"] and "cpu_count" in rec["provenance"]["machine"]
    with pytest.raises(ValueError, match="expected 'compare'"):
        read_record(p, "compare")
    (tmp_path / "y.json").write_text('{"kind": "eval"}')
    with pytest.raises(ValueError, match="not a trivla-min result record"):
        read_record(tmp_path / "y.json")
    with pytest.raises(ValueError, match=".json"):
        write_record(tmp_path / "z.txt", "eval", {})


def test_figures_command_draws_from_records_alone(tmp_path):
    from figures.__main__ import main

    assert main(["--out", str(tmp_path)]) == 0
    assert any(tmp_path.glob("*.png"))
    assert main(["--check"]) == 0


@pytest.mark.slow
def test_benchmarks_write_records_the_doc_tables_read(tmp_path, capsys):
    """``bench render / system2 / system3 --record``: records of their own kind, with the command,
    that the docs' generators turn into tables (the numbers the runs printed)."""
    import subprocess
    import sys

    from trivla_min.bench import system2 as bench_system2
    from trivla_min.bench import system3 as bench_system3

    rec = tmp_path / "bench_render_t.json"
    r = subprocess.run([sys.executable, "-m", "trivla_min.bench", "render", "--steps", "8", "--skip-generation",
                        "--record", str(rec)], capture_output=True, text=True, timeout=300)  # fmt: skip
    assert r.returncode == 0, r.stderr
    printed = json.loads(r.stdout.strip().splitlines()[-2])  # the JSON line, then "recorded ..."
    figures = read_record(rec, "bench_render")["figures"]
    assert figures["speedup_p50"] == printed["speedup_p50"]
    table = rt.render("bench_render bench_render_t", tmp_path)
    assert f"**{figures['speedup_p50']:.1f}x**" in table and "| not measured |" in table
    assert "python -m trivla_min.bench render --steps 8 --skip-generation --record" in table

    assert bench_system3.main(["--preset", "tiny", "--n", "2", "--run", "/nonexistent",
                               "--record", str(tmp_path / "s3.json")]) == 0  # fmt: skip
    f3 = read_record(tmp_path / "s3.json", "bench_system3")["figures"]
    assert f"**{f3['ratio_2views']:.1f}x**" in rt.render("bench_system3 s3", tmp_path)
    assert bench_system2.main(["--presets", "tiny", "--layers", "1", "--n", "2", "--no-bf16",
                               "--record", str(tmp_path / "s2.json")]) == 0  # fmt: skip
    rows = read_record(tmp_path / "s2.json", "bench_system2")["figures"]["rows"]
    table = rt.render("bench_system2 s2", tmp_path)
    assert (
        len(rows) == 2 and f"| {rows[0]['p50_ms']:.1f} / {rows[0]['p90_ms']:.1f} | {rows[1]['p50_ms']:.1f} /" in table
    )
    assert "| k = 1 |" in table and read_record(tmp_path / "s2.json")["provenance"]["threads"] == 1
    capsys.readouterr()


@pytest.mark.slow
def test_presets_benchmark_record_gives_the_presets_table(tmp_path, capsys):
    from trivla_min.bench import presets as bench_presets

    assert bench_presets.main(["--n", "2", "--record", str(tmp_path / "pr.json")]) == 0
    fp = read_record(tmp_path / "pr.json", "bench_presets")["figures"]
    table = rt.render("bench_presets pr", tmp_path)
    fast = fp["system2"]["fast (ViT 96 x 2, layer 2)"]["fp32"]
    assert f"| fast (ViT 96 x 2, layer 2) | {fast['p50_ms']:.1f} / {fast['p90_ms']:.1f} |" in table
    capsys.readouterr()


def test_sweep_record_renders_its_choice(tmp_path):
    """A sweep record (trivla-min sweep --record) renders as the command's own table: each
    budget's validation success, the paired difference to the table's budget, the choice."""

    def cell(s, d=None):
        paired = {"vs_reference": {"difference": d, "ci95": [d - 0.05, d + 0.05]}} if d is not None else {}
        return {"success": s, "ci95": [s - 0.1, s + 0.1], "seeds": [1], **paired}

    figs = {"label": "mt10_30n x0.1", "reference": 2400, "budgets": [1200, 2400, 4800], "missing": ["s3 at 4800 steps"],
            "rows": [{"variant": "full", "chosen": 4800, "budgets": {
                "1200": cell(0.3, -0.05), "2400": cell(0.35), "4800": cell(0.41, 0.06)}}]}  # fmt: skip
    write_record(tmp_path / "sw.json", "sweep", figs, command="trivla-min sweep --budgets 1200,2400,4800")
    md = rt.render("sweep_table sw", tmp_path)
    assert "| mt10_30n x0.1: row | 1200 steps | 2400 steps (table) | 4800 steps | chosen |" in md
    assert "| full | 0.300 (0.20-0.40) [1]; -0.050 (-0.10 to +0.00) | 0.350 (0.25-0.45) [1] |" in md
    assert "| **4800** |" in md and "--steps 4800" in md and "Not run yet: s3 at 4800 steps." in md
    assert "`trivla-min sweep --budgets 1200,2400,4800`" in md
    # rows swept by separate commands (one record each) share one headline cell
    two = dict(figs, rows=[dict(figs["rows"][0], variant="s2s3", chosen=2400)])
    write_record(tmp_path / "sw2.json", "sweep", two, command="trivla-min sweep --variants s2s3")
    both = rt.render("sweep_table sw sw2", tmp_path)
    assert both.count("| mt10_30n x0.1: row |") == 1 and "| s2s3 | 0.300" in both and "| full | 0.300" in both
    assert "`trivla-min sweep --variants s2s3`" in both and "`trivla-min sweep --budgets 1200,2400,4800`" in both
    cell_md = rt._CELLS["sweep"]("sw", "sw2", results=tmp_path)
    assert cell_md == (
        "full: 0.300 / 0.350 / 0.410 at 1200 / 2400 / 4800 steps, **4800** chosen; "
        "s2s3: 0.300 / 0.350 / 0.410 at 1200 / 2400 / 4800 steps, **2400** chosen"
    )


def test_headline_texts_quote_numbers_from_records(tmp_path):
    """A headline text's differences come from its records (``{diff:NAME}``), never typed by hand."""
    import re

    for what, _, _, paper in rt.HEADLINE:
        for text in (what, paper):
            typed = re.findall(r"(?<![\w.{])[+-]\d\.\d{2,}", rt._FILL.sub("", text))
            assert not typed, f"headline text holds a hand-written difference {typed}: {text!r}; use {{diff:NAME}}"
    paired = {"difference": -0.0123, "ci95": [-0.05, 0.031], "n_seeds": [3, 3]}
    prov = {"command": "x", "machine": {"cpu": "c"}, "threads": 1, "load_average": [0.5], "date": "d"}
    write_record(tmp_path / "c.json", "compare", {"paired": paired}, command="trivla-min compare ...")
    sweep = {"budgets": [1, 2], "reference": 2,
             "rows": [{"variant": "v", "budgets": {"1": {"vs_reference": paired}, "2": {}}}]}  # fmt: skip
    (tmp_path / "s.json").write_text(json.dumps({"schema": SCHEMA, "kind": "sweep", "provenance": prov,
                                                 "figures": sweep}))  # fmt: skip
    assert rt.fill("a {diff:c} b", tmp_path) == "a -0.012 (-0.05 to +0.03) b"
    assert rt.fill("{sweep:s:v:1}", tmp_path) == "-0.012 (-0.05 to +0.03)"
    assert rt.quoted("x {diff:c} {sweep:s:v:1}") == ["c", "s"]
    with pytest.raises(ValueError, match="no v at 2 steps"):
        rt.fill("{sweep:s:v:2}", tmp_path)
    with pytest.raises(FileNotFoundError, match="rerun its command"):
        rt.fill("{diff:missing}", tmp_path)
