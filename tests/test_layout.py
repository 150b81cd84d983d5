"""The package's layout by system holds: no import circle, dependencies point one way between
the subpackages, function-local imports only where they keep an optional dependency out, the
map in trivla_min/__init__.py and each subpackage's docstring is true to the tree, no function
is longer than 60 lines, and every preset table is a config class's (one way to configure).

The import graph is read from the source (every ``import`` / ``from ... import`` of a trivla_min
module, at any depth, except under ``if TYPE_CHECKING:`` and ``if __name__ == "__main__":``),
so a circle hidden inside a function counts as a circle."""

from __future__ import annotations

import ast
import re
from pathlib import Path

PKG = Path(__file__).resolve().parent.parent / "trivla_min"
# A subpackage may import only from those before it (bench measures anything, so it is last).
ORDER = ("core", "sim", "data", "system2", "system3", "system1", "viz", "experiments", "bench")
# Function-local imports of the package allowed, each for the reason named.
LOCAL_OK = {
    ("trivla_min.bench.policy", "trivla_min.system2.vlm"): "builds System 2 only for the variant timed",
    ("trivla_min.bench.policy", "trivla_min.system3.video"): "builds System 3 only for the variant timed",
    ("trivla_min.experiments.evaluate", "trivla_min.data.episode_log"): "the viewers' record, with --record-*",
    ("trivla_min.experiments.evaluate", "trivla_min.viz.rerun_log"): "optional viewers extra (rerun-sdk)",
    ("trivla_min.experiments.evaluate", "trivla_min.viz.viser_app"): "optional viewers extra (viser)",
}


def _modules() -> dict[str, Path]:
    out = {}
    for p in PKG.rglob("*.py"):
        name = ".".join(p.relative_to(PKG.parent).with_suffix("").parts)
        out[name.removesuffix(".__init__")] = p
    return out


def _imports(path: Path, modules: dict) -> list[tuple[str, bool]]:
    """(imported trivla_min module, at module level?) for every import in the file."""
    tree = ast.parse(path.read_text())
    skip = set()
    for n in ast.walk(tree):
        if isinstance(n, ast.If) and re.search(r"TYPE_CHECKING|__name__", ast.unparse(n.test)):
            skip.update(id(m) for m in ast.walk(n))
    top = {id(n) for n in tree.body}
    for n in tree.body:  # a try/except at module level is still module level
        if isinstance(n, ast.Try):
            top.update(id(m) for m in ast.walk(n))
    out = []
    for n in ast.walk(tree):
        if id(n) in skip:
            continue
        names = []
        if isinstance(n, ast.ImportFrom) and n.level == 0 and (n.module or "").startswith("trivla_min"):
            names = [f"{n.module}.{a.name}" if f"{n.module}.{a.name}" in modules else n.module for a in n.names]
        elif isinstance(n, ast.Import):
            names = [a.name for a in n.names if a.name.startswith("trivla_min")]
        out += [(m, id(n) in top) for m in names if m in modules and m != "trivla_min"]
    return out


def _graph():
    modules = _modules()
    return modules, {m: _imports(p, modules) for m, p in modules.items()}


def test_no_import_circle():
    _, graph = _graph()
    edges = {m: {t for t, _ in deps if t != m} for m, deps in graph.items()}
    state: dict[str, int] = {}

    def visit(m: str, path: list[str]) -> None:
        state[m] = 1
        for t in sorted(edges.get(m, ())):
            if state.get(t) == 1:
                raise AssertionError("import circle: " + " -> ".join(path[path.index(t) :] + [m, t]))
            if t not in state:
                visit(t, path + [t])
        state[m] = 2

    for m in sorted(edges):
        if m not in state:
            visit(m, [m])


def test_subpackages_depend_one_way():
    _, graph = _graph()
    rank = {p: i for i, p in enumerate(ORDER)}
    bad = []
    for m, deps in graph.items():
        parts = m.split(".")
        if len(parts) < 3 or parts[1] not in rank:
            continue
        for t, _ in deps:
            tp = t.split(".")[1] if t.count(".") >= 1 else None
            if tp in rank and rank[tp] > rank[parts[1]]:
                bad.append(f"{m} imports {t}")
    assert not bad, "a subpackage imports one after it in " + " < ".join(ORDER) + ":\n" + "\n".join(bad)


def test_function_local_imports_only_where_named():
    _, graph = _graph()
    local = {(m, t) for m, deps in graph.items() for t, at_top in deps if not at_top and t != m}
    unexplained = sorted(local - set(LOCAL_OK))
    assert not unexplained, "function-local imports of the package (hoist them, or name the reason in LOCAL_OK):\n" + (
        "\n".join(f"{m} -> {t}" for m, t in unexplained)
    )
    stale = sorted(set(LOCAL_OK) - local)
    assert not stale, f"LOCAL_OK names imports that are gone: {stale}"


def test_the_package_map_is_true_to_the_tree():
    import trivla_min

    subpackages = sorted(p.name for p in PKG.iterdir() if (p / "__init__.py").is_file())
    top_doc = trivla_min.__doc__
    for sub in subpackages:
        assert re.search(rf"^\s+{sub}/", top_doc, re.M), f"trivla_min/__init__.py's map lacks {sub}/"
        doc = (PKG / sub / "__init__.py").read_text()
        for f in sorted((PKG / sub).glob("*.py")):
            if f.stem in ("__init__", "__main__"):
                continue
            assert re.search(rf"^\s*{f.stem}\s", doc, re.M), f"trivla_min/{sub}/__init__.py's map lacks {f.stem}"
    for line in re.findall(r"^\s+(\w+)/\s", top_doc, re.M):
        assert line in subpackages, f"trivla_min/__init__.py's map names {line}/, which does not exist"
    readme = (PKG.parent / "README.md").read_text()
    for sub in subpackages:
        assert re.search(rf"^\s+{sub}/", readme, re.M), f"README's package map lacks {sub}/"


MAX_FUNCTION_LINES = 60  # def line to last line; a longer function is split into named steps


def test_no_function_longer_than_the_limit():
    roots = [PKG, PKG.parent / "data_tools", PKG.parent / "figures"]
    long = []
    for f in sorted(p for r in roots for p in r.rglob("*.py")):
        for n in ast.walk(ast.parse(f.read_text())):
            size = n.end_lineno - n.lineno + 1 if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)) else 0
            if size > MAX_FUNCTION_LINES:
                long.append(f"{f.relative_to(PKG.parent)}:{n.lineno} {n.name} ({n.end_lineno - n.lineno + 1} lines)")
    assert not long, "functions over the limit:\n" + "\n".join(long)


def test_every_preset_table_is_a_config_class_attribute():
    """One way to configure: presets live on their dataclass (core.config.Presets), never in a
    module-level table or a function of their own."""
    import dataclasses
    import importlib

    from trivla_min.core.config import Presets

    modules, _ = _graph()
    found = []
    for name, path in modules.items():
        text = path.read_text()
        assert not re.search(r"^[A-Z_]*PRESETS\s*=", text, re.M), f"{name}: a module-level preset table"
        assert not re.search(r"^def (\w+_)?preset\(", text, re.M), f"{name}: a preset function outside a config class"
        if "PRESETS: ClassVar" in text:
            mod = importlib.import_module(name)
            for obj in vars(mod).values():
                if isinstance(obj, type) and "PRESETS" in vars(obj) and obj is not Presets:
                    assert issubclass(obj, Presets) and dataclasses.is_dataclass(obj), obj
                    for preset in obj.PRESETS:
                        if obj.__name__ != "ReproPreset":  # the main job's presets carry their own name
                            assert isinstance(obj.preset(preset), obj)
                    found.append(obj.__name__)
    want = {"DiTConfig", "VideoFormerConfig", "PolicyConfig", "TrainConfig", "VLMConfig", "VLMTrainConfig",
            "VideoConfig", "VideoTrainConfig", "ReproPreset"}  # fmt: skip
    assert want <= set(found), sorted(want - set(found))
