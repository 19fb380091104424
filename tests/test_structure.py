"""The package's shape: no import cycle between spom's modules (function-level imports included),
and no module that cites a file the project does not contain."""

import ast
import re
from pathlib import Path

SRC = Path(__file__).parent.parent / "src"
PACKAGE = SRC / "spom"


def _module_name(path: Path) -> str:
    parts = path.relative_to(SRC).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph() -> dict[str, set[str]]:
    """spom module → the spom modules it imports anywhere in its body (the package of a
    `from X import name` counts as X, or X.name where that is a module)."""
    modules = {_module_name(p): p for p in PACKAGE.rglob("*.py")}
    graph = {}
    for name, path in modules.items():
        deps = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                targets = [f"{node.module}.{a.name}" if f"{node.module}.{a.name}" in modules else node.module
                           for a in node.names]
            else:
                continue
            deps |= {t for t in targets if t in modules and t != name}
        graph[name] = deps
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph[v]:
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
                out.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    return out


def test_the_cycle_finder_finds_a_cycle():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_no_import_cycle_inside_spom():
    graph = import_graph()
    assert "spom.model.repformer" in graph["spom.train"]  # the graph is really read
    assert cycles(graph) == []


def test_the_method_reads_bottom_up():
    """data → backbones → features (cache) → narration → representation → model → train / evaluate →
    baselines → bench → passes → serve → cli: no layer imports one above it."""
    order = ["spom.data", "spom.backbones", "spom.features", "spom.narration", "spom.representation",
             "spom.model", "spom.train", "spom.presets", "spom.experiment", "spom.baselines", "spom.bench",
             "spom.passes", "spom.serve", "spom.cli"]

    def layer(module):
        hits = [i for i, p in enumerate(order) if module == p or module.startswith(p + ".")]
        return hits[0] if hits else None

    for module, deps in import_graph().items():
        for dep in deps:
            if layer(module) is not None and layer(dep) is not None:
                assert layer(dep) <= layer(module), f"{module} imports {dep}, a layer above it"


def test_no_reference_to_files_outside_the_repository():
    root = PACKAGE.parent.parent
    cited = re.compile(r"DESIGN\.md")
    for path in [*root.glob("src/**/*.py"), *root.glob("src/**/*.toml"), *root.glob("tests/*.py"),
                 *root.glob("benchmarks/*.py"), root / "README.md", *root.glob("docs/*.md")]:
        if path.resolve() == Path(__file__).resolve():
            continue
        assert not cited.search(path.read_text()), f"{path} cites a file the project does not contain"
    for doc in re.findall(r"docs/[\w.-]+\.md", "".join(p.read_text() for p in root.glob("src/**/*.py"))):
        assert (root / doc).is_file(), f"the code cites {doc}, which does not exist"
