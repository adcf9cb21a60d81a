"""The import graph of the project's own modules, read from the source (imports inside functions
included): no module imports itself back through others, and no service reaches into another
service's package (what two services share lives in ``services/common`` or the library)."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = {"cbfocus": ROOT / "src" / "cbfocus", "services": ROOT / "services", "clients": ROOT / "clients",
            "harness": ROOT / "harness"}


def _modules() -> dict[str, Path]:
    out = {}
    for top, folder in PACKAGES.items():
        for p in folder.rglob("*.py"):
            parts = [top, *p.relative_to(folder).with_suffix("").parts]
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = p
    return out


def import_graph() -> dict[str, set[str]]:
    """Module -> the project's modules it imports (a package's ``__init__`` only where it is
    named itself, not as the parent of a module imported from it)."""
    mods = _modules()
    graph: dict[str, set[str]] = {m: set() for m in mods}
    for m, path in mods.items():
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [f"{node.module}.{a.name}" if f"{node.module}.{a.name}" in mods else node.module
                         for a in node.names]
            elif isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            else:
                continue
            graph[m] |= {n for n in names if n in mods and n != m and not m.startswith(n + ".")}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan's algorithm, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out = []
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                elif w in on_stack:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    out.append(sorted(comp))
    return out


def test_cycle_finder_finds_a_cycle():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycles():
    assert cycles(import_graph()) == []


def test_services_share_only_through_common():
    graph = import_graph()
    crossing = sorted(f"{m} -> {n}" for m, deps in graph.items() if m.startswith("services.")
                      for n in deps if n.startswith("services.") and n.split(".")[1] not in (m.split(".")[1], "common")
                      and m.split(".")[1] != "launch")
    assert crossing == []


def test_the_services_need_no_simulator():
    """Nothing a service imports, through any chain of the project's modules (imports inside
    functions included), is the benchmark (``cbfocus.sim``, ``harness``) or imports ManiSkill,
    SAPIEN or gymnasium: the serving image needs no simulator (scripts/setup.sh's ``serve``)."""
    graph, mods = import_graph(), _modules()
    seen, todo = set(), [m for m in graph if m.startswith("services")]
    while todo:
        m = todo.pop()
        if m not in seen:
            seen.add(m)
            todo.extend(graph[m])
    assert not [m for m in seen if m.startswith(("cbfocus.sim", "harness"))], sorted(
        m for m in seen if m.startswith(("cbfocus.sim", "harness")))
    sim = ("mani_skill", "sapien", "gymnasium")
    found = []
    for m in seen:
        for node in ast.walk(ast.parse(mods[m].read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module] if isinstance(node, ast.ImportFrom) and node.module and node.level == 0 else [])
            found += [f"{m}: {n}" for n in names if n.split(".")[0] in sim]
    assert not found, found
