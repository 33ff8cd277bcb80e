"""The repository's layout contracts: the library never imports the tools package, the
package ships only weights and their card, official checkpoints load without weights_tools."""
from __future__ import annotations

import ast
import subprocess
import sys
import textwrap

from conftest import REPO_ROOT

FIXTURE = REPO_ROOT.parent / "shared" / "fixtures" / "official" / "official_format_random.pth"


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
    assert files and all(f.endswith(".safetensors") or f == "MODEL_CARD.md" for f in files), files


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
