"""The import rules of docs/architecture.md, checked on the source."""

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "pcreg"

COMPONENTS = ("serialization", "ops", "geometry", "solvers", "metrics", "nn", "losses", "features")
FORBIDDEN_FOR_COMPONENTS = ("data", "registration", "training", "models", "cli", "demo", "viz", "io")
CORE = ("exceptions", "validation", "config", "_array", "_numba")
# pcreg.models (the network) sits beside registration and training in layer 3 but below both: they use it.
FORBIDDEN_FOR_MODELS = ("registration", "training", "cli", "demo")


def _pcreg_imports(path: Path) -> set[str]:
    """Top-level pcreg subpackages imported by a module (absolute or relative)."""
    tree = ast.parse(path.read_text())
    rel = path.relative_to(PKG).with_suffix("")
    package_parts = list(rel.parts[:-1]) if rel.name != "__init__" else list(rel.parts[:-1])
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.startswith("pcreg."):
                    found.add(alias.name.split(".")[1])
        elif isinstance(node, ast.ImportFrom):
            if node.level == 0 and node.module and node.module.startswith("pcreg."):
                found.add(node.module.split(".")[1])
            elif node.level > 0:
                base = package_parts[: len(package_parts) - (node.level - 1)] if node.level > 1 else package_parts
                parts = base + (node.module.split(".") if node.module else [])
                if parts:
                    found.add(parts[0])
                else:
                    found.update(a.name for a in node.names)
    return found


def _modules_of(name: str):
    path = PKG / name
    return sorted(path.rglob("*.py")) if path.is_dir() else [PKG / f"{name}.py"]


def test_components_do_not_import_upper_layers():
    for comp in COMPONENTS:
        for mod in _modules_of(comp):
            if not mod.exists():
                continue
            bad = _pcreg_imports(mod) & set(FORBIDDEN_FOR_COMPONENTS)
            assert not bad, f"{mod.relative_to(PKG)} imports upper layer(s) {sorted(bad)}"


def test_models_do_not_import_estimators_training_or_front_ends():
    for mod in _modules_of("models"):
        bad = _pcreg_imports(mod) & set(FORBIDDEN_FOR_MODELS)
        assert not bad, f"{mod.relative_to(PKG)} imports upper layer(s) {sorted(bad)}"


def test_core_imports_only_core():
    for core in CORE:
        mod = PKG / f"{core}.py"
        bad = _pcreg_imports(mod) - set(CORE)
        assert not bad, f"{mod.name} imports {sorted(bad)}"


TORCH_FREE = ("serialization", "ops", "geometry", "solvers", "metrics", "data", "io") + CORE


def test_torch_free_layers_do_not_import_torch_or_open3d_at_import_time():
    for mod in (m for name in TORCH_FREE for m in _modules_of(name) if m.exists()):
        tree = ast.parse(mod.read_text())
        for node in tree.body:
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            for n in names:
                assert n.split(".")[0] not in ("torch", "open3d"), f"{mod.relative_to(PKG)} imports {n} at import time"
