"""The layering of the tree: no import loop between modules or packages, a core that imports no
transport, and a rig vocabulary that imports nothing at all beyond the standard library.

The packages, bottom up: ffva_service (the rig vocabulary, the core, the wire contract and the
controller's shell), plant_emulator (the emulator's physics and its shell; it may use the core),
api (the REST API; it may use ffva_service) and ffva_service.tools (the command line and the tools,
which wire all of them together; nothing imports them).
"""
from __future__ import annotations

import ast
import subprocess
import sys
import textwrap
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
PACKAGES = ("ffva_service.tools", "ffva_service", "plant_emulator", "api")  # longest prefix first
CORE = ("ffva_service.rig", "ffva_service.profile", "ffva_service.piston", "ffva_service.strategy",
        "ffva_service.transients", "ffva_service.repetitive", "ffva_service.memory", "ffva_service.design_model",
        "ffva_service.inner_loop", "ffva_service.first_offers",
        "ffva_service.control_kernel", "ffva_service.controller", "ffva_service.identification",
        "ffva_service.data_dir", "ffva_service.sample_sequence", "ffva_service.timing_stats",
        "ffva_service.recording.spec", "ffva_service.recording.recorder",
        "plant_emulator.engine", "plant_emulator.params", "plant_emulator.physics",
        "plant_emulator.plant", "plant_emulator.linear_model")
TRANSPORTS = ("zenoh", "msgpack", "fastapi", "uvicorn", "starlette", "pydantic", "httpx")


def _modules() -> dict[str, Path]:
    found = {}
    for top in ("ffva_service", "plant_emulator", "api"):
        for path in (REPO / top).rglob("*.py"):
            parts = list(path.relative_to(REPO).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            found[".".join(parts)] = path
    return found


def import_graph() -> dict[str, set[str]]:
    """module -> the modules of the tree it imports (at the top or inside a function alike)."""
    modules = _modules()
    graph = {name: set() for name in modules}
    for name, path in modules.items():
        package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    base = ".".join(package[:len(package) - node.level + 1] + ([base] if base else []))
                targets = [base] + [f"{base}.{alias.name}" for alias in node.names]
            else:
                continue
            for target in targets:
                while target and target not in modules:
                    target = target.rpartition(".")[0]
                if target and target != name:
                    graph[name].add(target)
    return graph


def loops(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one node (Tarjan), each sorted."""
    index, low, stack, on_stack, found = {}, {}, [], set(), []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def package_of(module: str) -> str:
    return next(p for p in PACKAGES if module == p or module.startswith(p + "."))


def package_graph(graph: dict[str, set[str]]) -> dict[str, set[str]]:
    packages = {p: set() for p in PACKAGES}
    for module, targets in graph.items():
        for target in targets:
            if package_of(target) != package_of(module):
                packages[package_of(module)].add(package_of(target))
    return packages


def test_loop_finder_finds_a_loop():
    assert loops({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert loops({"a": {"b"}, "b": set()}) == []


def test_no_module_imports_in_a_loop():
    graph = import_graph()
    assert "ffva_service.controller" in graph and "ffva_service.rig" in graph["ffva_service.controller"]
    assert loops(graph) == []


def test_no_package_imports_in_a_loop():
    packages = package_graph(import_graph())
    assert "ffva_service" in packages["plant_emulator"]  # the emulator speaks the rig's vocabulary
    assert loops(packages) == [], packages
    assert packages["ffva_service"] == set(), "the core and the controller's shell import no other package"


_BLOCKED_IMPORT = textwrap.dedent("""
    import importlib, sys

    class Blocked:
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in BLOCKED:
                raise ImportError(f"{name} is blocked")

    BLOCKED = set(sys.argv[1].split(","))
    sys.meta_path.insert(0, Blocked())
    failed = []
    for module in sys.argv[2].split(","):
        try:
            importlib.import_module(module)
        except ImportError as exc:
            failed.append(f"{module}: {exc}")
    print("\\n".join(failed))
    """)


def _import_blocked(blocked: tuple[str, ...], modules: tuple[str, ...]) -> list[str]:
    """The modules that fail to import in a fresh interpreter where the `blocked` packages cannot be
    imported, each with why."""
    done = subprocess.run([sys.executable, "-c", _BLOCKED_IMPORT, ",".join(blocked), ",".join(modules)],
                          cwd=REPO, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    return [line for line in done.stdout.splitlines() if line]


def test_the_core_imports_no_transport():
    assert _import_blocked(TRANSPORTS, CORE) == []
    # the block works: the wire contract (msgpack, zenoh) and the API do not import under it
    failed = _import_blocked(TRANSPORTS, ("ffva_service.wire", "api.app"))
    assert [line.split(":")[0] for line in failed] == ["ffva_service.wire", "api.app"], failed


def test_the_rig_vocabulary_needs_only_the_standard_library():
    assert _import_blocked(("numpy", "scipy", "numba") + TRANSPORTS, ("ffva_service.rig",)) == []
    assert _import_blocked(("numpy",), ("ffva_service.strategy",)) != []  # the block works


def test_the_data_directory_needs_no_scipy_nor_numba():
    """Its savers run in short-lived processes too (a writer started per save in the atomicity test):
    importing scipy.signal alone takes about a second here."""
    assert _import_blocked(("scipy", "numba") + TRANSPORTS, ("ffva_service.data_dir",)) == []
