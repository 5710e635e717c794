"""The layering docs/ARCHITECTURE.md states, enforced on the source (imports read with ``ast``, lazy ones included):

* nothing under ``calibbev/`` imports ``service`` (``calibbev serve`` excepted, lazily, inside its command);
* inference (the engine, evaluation, the model, the data readers) never imports training (``calibbev.train``) or the
  command line;
* ``clients/`` imports neither torch nor the library nor the service;
* ``service/`` does not import the tests, and no product code looks an engine up by name or knows the test double;
* no import circles among the modules of ``calibbev`` and ``service``.
"""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
ROOTS = {"calibbev": REPO, "service": REPO, "calibbev_client": REPO / "clients" / "python"}


def _modules() -> dict[str, Path]:
    out = {}
    for pkg, base in ROOTS.items():
        for p in sorted((base / pkg).rglob("*.py")):
            name = ".".join(p.relative_to(base).with_suffix("").parts)
            out[name.removesuffix(".__init__")] = p
    return out


MODULES = _modules()


def _imports(path: Path) -> list[tuple[str, int, bool]]:
    """``(imported module, line, lazy)`` for every import in the file (``lazy``: inside a function)."""
    tree = ast.parse(path.read_text(), str(path))
    lazy_lines: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            lazy_lines |= {n.lineno for n in ast.walk(node) if isinstance(n, (ast.Import, ast.ImportFrom))}
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno, node.lineno in lazy_lines) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            for a in node.names:  # "from pkg import submodule" imports the submodule
                full = f"{node.module}.{a.name}"
                out.append((full if full in MODULES else node.module, node.lineno, node.lineno in lazy_lines))
    return out


def _resolve(name: str) -> str | None:
    while name:
        if name in MODULES:
            return name
        name = name.rpartition(".")[0]
    return None


IMPORTS = {m: _imports(p) for m, p in MODULES.items()}


def _violations(sources: str | tuple[str, ...], targets: tuple[str, ...], allow: set[str] | None = None
                ) -> list[str]:
    out = []
    for mod, imps in IMPORTS.items():
        if not mod.startswith(sources) or mod in (allow or set()):
            continue
        for name, line, lazy in imps:
            if name in targets or name.startswith(tuple(t + "." for t in targets)):
                out.append(f"{MODULES[mod].relative_to(REPO)}:{line} imports {name}{' (lazily)' if lazy else ''}")
    return out


def test_the_library_does_not_import_the_service():
    bad = _violations("calibbev", ("service",), allow={"calibbev.commands.serve_cmd"})
    assert not bad, "calibbev must not import the service:\n" + "\n".join(bad)
    # `calibbev serve` may, but only inside the command (the library imports without the service's dependencies)
    serve = [(n, lazy) for n, _, lazy in IMPORTS["calibbev.commands.serve_cmd"] if n.startswith("service")]
    assert serve and all(lazy for _, lazy in serve), serve


INFERENCE = ("calibbev.engine", "calibbev.evaluate", "calibbev.model", "calibbev.data", "calibbev.samples",
             "calibbev.train_config", "calibbev.edge_align", "calibbev.aggregate", "calibbev.diagnostics",
             "calibbev.overlays", "calibbev.results", "calibbev.rig", "calibbev.geometry")


def test_inference_does_not_import_training_or_the_command_line():
    assert "calibbev.engine.calibrate" in MODULES and "calibbev.model.checkpoint" in MODULES
    bad = _violations(INFERENCE, ("calibbev.train", "calibbev.cli", "calibbev.commands"))
    assert not bad, "inference must not import training or the CLI:\n" + "\n".join(bad)


def test_the_client_imports_neither_torch_nor_the_library():
    bad = _violations("calibbev_client", ("torch", "numpy", "calibbev", "service"))
    assert not bad, "\n".join(bad)


def test_no_product_code_knows_the_test_double_or_looks_an_engine_up_by_name():
    bad = _violations(("calibbev", "service"), ("tests",))
    bad += _violations(("service", "calibbev.engine"), ("importlib",))
    for mod, path in MODULES.items():
        if mod.startswith(("calibbev", "service")) and "engine_double" in path.read_text():
            bad.append(f"{path.relative_to(REPO)} mentions the engine double")
    assert not bad, "\n".join(bad)
    assert not (REPO / "service" / "testing").exists()


def _cycles() -> list[list[str]]:
    graph: dict[str, set[str]] = defaultdict(set)
    for mod, imps in IMPORTS.items():
        for name, _, _ in imps:
            target = _resolve(name)
            if target and target != mod and not mod.startswith(target + "."):  # a package's own children aside
                graph[mod].add(target)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in sorted(MODULES):
        if v not in index:
            visit(v)
    return found


def test_no_import_circles():
    cycles = _cycles()
    assert not cycles, "import circles:\n" + "\n".join(" <-> ".join(c) for c in cycles)


def test_the_circle_finder_finds_a_circle(monkeypatch):
    """The checker itself: two modules that import each other are reported."""
    monkeypatch.setitem(MODULES, "fake_a", Path("fake_a.py"))
    monkeypatch.setitem(MODULES, "fake_b", Path("fake_b.py"))
    monkeypatch.setitem(IMPORTS, "fake_a", [("fake_b", 1, False)])
    monkeypatch.setitem(IMPORTS, "fake_b", [("fake_a", 1, True)])
    assert ["fake_a", "fake_b"] in _cycles()


def test_comments_cite_the_project_docs_not_a_design_note_outside_the_repository():
    bad = []
    for folder in ("calibbev", "service", "clients", "bench", "docs", "docker", "rigs"):
        for p in (REPO / folder).rglob("*"):
            if p.suffix in (".py", ".md", ".yaml", ".yml", ".sh") and "DESIGN §" in p.read_text(errors="ignore"):
                bad.append(str(p.relative_to(REPO)))
    assert not bad, f"cite docs/ instead of DESIGN §N in: {bad}"
