"""ARCHITECTURE.md §2: the core never imports torch, service, models or export at import time."""

import ast
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
FORBIDDEN = {"torch", "torchvision", "service", "models", "export"}


def module_level_imports(path: Path) -> set[str]:
    """Top-level package names imported outside function bodies (those run at import time)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    names: set[str] = set()

    def visit(node, in_function):
        for child in ast.iter_child_nodes(node):
            fn = in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            if not fn and isinstance(child, ast.Import):
                names.update(a.name.split(".")[0] for a in child.names)
            elif not fn and isinstance(child, ast.ImportFrom) and child.module and child.level == 0:
                names.add(child.module.split(".")[0])
            visit(child, fn)

    visit(tree, False)
    return names


def test_core_modules_do_not_import_forbidden_packages():
    files = sorted((REPO / "ride").rglob("*.py"))
    assert len(files) >= 8
    bad = {str(f.relative_to(REPO)): sorted(module_level_imports(f) & FORBIDDEN) for f in files}
    assert {k: v for k, v in bad.items() if v} == {}


def test_checker_sees_imports():
    # the walk must catch both forms at module level and ignore imports inside functions
    src = "import torch.nn\nfrom service.app import x\ndef f():\n    import models\n"
    tmp = REPO / "tests" / "_layering_probe.py"
    try:
        tmp.write_text(src)
        assert module_level_imports(tmp) == {"torch", "service"}
    finally:
        tmp.unlink()


def test_importing_every_core_module_loads_no_torch():
    mods = [".".join(p.relative_to(REPO).with_suffix("").parts) for p in sorted((REPO / "ride").rglob("*.py"))]
    mods = [m.removesuffix(".__init__") for m in mods]
    code = "import importlib, sys\n" + "".join(f"importlib.import_module({m!r})\n" for m in mods)
    code += "bad = [m for m in sys.modules if m.split('.')[0] in %r]\nassert not bad, bad\n" % (FORBIDDEN,)
    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO, timeout=300)
