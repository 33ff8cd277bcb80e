"""The repository's layout contracts: the layers of vsmatch (inference core -> applications ->
CLI, training in its own subpackage; docs/architecture.md), the library never imports the tools
package, the package ships only weights, their card and the confidence coefficients fitted for
them, official checkpoints load without weights_tools."""
from __future__ import annotations

import ast
import subprocess
import sys
import textwrap

from conftest import REPO_ROOT

FIXTURE = REPO_ROOT.parent / "shared" / "fixtures" / "official" / "official_format_random.pth"
PACKAGE = REPO_ROOT / "vsmatch"


def _module_name(path):
    parts = list(path.relative_to(REPO_ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {_module_name(p): p for p in PACKAGE.rglob("*.py")}


def _resolve(module, node):
    """The absolute name an ``ImportFrom`` node names (relative imports resolved)."""
    if node.level == 0:
        return node.module
    base = module.split(".")
    if not MODULES[module].name == "__init__.py":
        base = base[:-1]
    base = base[:len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def project_imports(module):
    """Every vsmatch module that ``module`` imports, at the top or inside a function (an import
    inside a function is still an arrow): ``from vsmatch.x import y`` counts as vsmatch.x.y
    when that is a module, else as vsmatch.x."""
    tree = ast.parse(MODULES[module].read_text(), str(MODULES[module]))
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = _resolve(module, node)
            names = [f"{base}.{a.name}" if f"{base}.{a.name}" in MODULES else base for a in node.names]
        else:
            continue
        found.update(n for n in names if n in MODULES and n != module)
    return found


GRAPH = {m: project_imports(m) for m in MODULES}


def _within(module, prefixes):
    return any(module == p or module.startswith(p + ".") for p in prefixes)


#: The layers (docs/architecture.md). The inference core knows nothing above it; applications
#: use the core and each other's package interface only (``vsmatch.batch``, not
#: ``vsmatch.batch.run``); the CLI sits on top; training is its own subpackage.
CORE = ("vsmatch.calibration", "vsmatch.camera", "vsmatch.confidence", "vsmatch.errors", "vsmatch.features", "vsmatch.files", "vsmatch.geometry",
        "vsmatch.methods", "vsmatch.model", "vsmatch.pairs", "vsmatch.pipeline", "vsmatch.result",
        "vsmatch.robust", "vsmatch.runtime", "vsmatch.side", "vsmatch.threads")
APPLICATIONS = ("vsmatch.adapt", "vsmatch.batch", "vsmatch.colmap", "vsmatch.evaluate", "vsmatch.export",
                "vsmatch.viz")
#: The worker pools batch and eval share and the stage progress bars: application modules every
#: application may use.
SHARED_APPLICATION = ("vsmatch.parallel", "vsmatch.progress")
CLI = ("vsmatch.cli",)
TRAINING = ("vsmatch.training",)
#: The commands that train (train, dataset, adapt) are the only modules outside vsmatch.training
#: that may import it.
TRAINING_USERS = ("vsmatch.cli.training", "vsmatch.cli.adapt", "vsmatch.adapt")
MAX_LINES = 600


def _layer(module):
    for name, prefixes in (("core", CORE), ("application", APPLICATIONS + SHARED_APPLICATION), ("cli", CLI),
                           ("training", TRAINING)):
        if _within(module, prefixes):
            return name
    return "core" if module == "vsmatch" else None


def _application(module):
    """The application package a module belongs to (vsmatch.batch for vsmatch.batch.run)."""
    return next((p for p in APPLICATIONS if _within(module, (p,))), None)


def test_every_module_has_a_layer():
    assert not [m for m in MODULES if _layer(m) is None], "add the module to a layer of tests/test_layout.py"


def test_core_imports_no_application_cli_or_training():
    offenders = sorted(f"{m} -> {t}" for m, targets in GRAPH.items() if _layer(m) == "core"
                       for t in targets if _layer(t) != "core")
    assert not offenders, offenders


def test_applications_use_each_other_only_through_their_package():
    offenders = []
    for m, targets in GRAPH.items():
        own = _application(m)
        if _layer(m) != "application":
            continue
        for t in targets:
            other = _application(t)
            if _layer(t) == "cli" or (other is not None and other != own and t != other):
                offenders.append(f"{m} -> {t}")
    assert not offenders, offenders


def test_only_training_commands_reach_the_training_package():
    offenders = sorted(f"{m} -> {t}" for m, targets in GRAPH.items() if not _within(m, TRAINING)
                       and not _within(m, TRAINING_USERS) for t in targets if _within(t, TRAINING))
    assert not offenders, offenders


def test_training_imports_no_cli():
    offenders = sorted(f"{m} -> {t}" for m, targets in GRAPH.items() if _within(m, TRAINING)
                       for t in targets if _within(t, CLI))
    assert not offenders, offenders


def test_no_module_over_600_lines():
    long = {m: n for m, p in MODULES.items() if (n := len(p.read_text().splitlines())) > MAX_LINES}
    assert not long, long


def test_layer_rules_find_offences():
    """The rules above can fail: a core module importing an application, an application reaching
    into another's module, and a command outside the training ones reaching training are found."""
    assert _layer("vsmatch.pipeline") == "core" and _layer("vsmatch.batch.run") == "application"
    assert _application("vsmatch.colmap.report") == "vsmatch.colmap"
    assert _within("vsmatch.cli.pose", CLI) and not _within("vsmatch.cli.pose", TRAINING_USERS)
    assert _within("vsmatch.training.train", TRAINING) and not _within("vsmatch.trainingx", TRAINING)


def _imports(path):
    tree = ast.parse(path.read_text(), str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            yield from (a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            yield node.module


def test_library_does_not_import_weights_tools():
    offenders = [f"{p.relative_to(REPO_ROOT)}: {m}" for p in (REPO_ROOT / "vsmatch").rglob("*.py")
                 for m in _imports(p) if m.split(".")[0] == "weights_tools"]
    assert not offenders, offenders


def test_package_weights_folder_holds_only_shipped_files():
    files = sorted(p.name for p in (REPO_ROOT / "vsmatch" / "weights").iterdir() if p.name != "__pycache__")
    # vsformer_graph.onnx: the network's graph without weights (backend auto, < 1 MB);
    # confidence.json: vsmatch/confidence.py's coefficients for the shipped weights
    shipped = ("MODEL_CARD.md", "vsformer_graph.onnx", "confidence.json")
    assert files and all(f.endswith(".safetensors") or f in shipped for f in files), files


def test_confidence_coefficients_name_shipped_weights():
    """confidence.json is small and belongs to a weights file that ships beside it."""
    import json

    from vsmatch.runtime import weights_digest

    path = REPO_ROOT / "vsmatch" / "weights" / "confidence.json"
    assert path.is_file() and path.stat().st_size < 20_000
    sha = json.loads(path.read_text())["weights_sha256"]
    shipped = {weights_digest(p) for p in path.parent.glob("*.safetensors")}
    assert sha in shipped


def test_official_checkpoint_loads_with_weights_tools_blocked():
    code = textwrap.dedent(f"""
        import sys
        class Block:
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] == "weights_tools":
                    raise ImportError("blocked: " + name)
        sys.meta_path.insert(0, Block())
        from vsmatch.model import load
        net = load({str(FIXTURE)!r})
        print(net.config.variant, sum(p.numel() for p in net.parameters()))
    """)
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO_ROOT, timeout=300)
    assert p.returncode == 0, p.stderr
    assert p.stdout.split()[0] == "default"


def _cycle(graph):
    """One import cycle of ``graph`` as a list of modules, or None (depth-first search)."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(m):
        state[m] = 1
        path.append(m)
        for t in sorted(graph[m]):
            if state.get(t) == 1:
                return path[path.index(t):] + [t]
            if t not in state:
                found = visit(t)
                if found:
                    return found
        path.pop()
        state[m] = 2
        return None

    for m in sorted(graph):
        if m not in state:
            found = visit(m)
            if found:
                return found
    return None


def test_cycle_finder_finds_a_cycle():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None


def test_no_import_cycle():
    """No cycle among vsmatch's modules, counting imports inside functions (a package's
    ``__init__`` that re-exports its modules is an arrow like any other)."""
    assert _cycle(GRAPH) is None, " -> ".join(_cycle(GRAPH))
