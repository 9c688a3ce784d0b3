"""Every ```python block of the documentation runs as written (blocks of one page share a namespace)."""

import re
from pathlib import Path

import pytest

DOCS = Path(__file__).resolve().parents[1] / "docs"
README = DOCS.parent / "README.md"
PAGES = sorted(DOCS.glob("*.md")) + sorted((DOCS / "guide").glob("*.md")) + [README]
PUBLIC_MODULES = ("serialization", "ops", "geometry", "solvers", "metrics", "data", "io", "validation", "exceptions",
                  "registration", "features", "viz", "cli", "nn.scan", "nn.mamba", "nn.attention", "nn.hybrid",
                  "nn.kpconv", "nn.backbone", "nn.flops", "nn.keypoints", "nn.matching", "nn.compatibility",
                  "nn.coarse", "losses", "models", "models.mtpcr", "models.config", "models.upstream", "config", "data.synthetic", "data.augment", "data.collate",
                  "data.threedmatch", "data.kitti", "data.eth", "data.pair_files", "registration.evaluation", "registration.learned",
                  "registration.voting",
                  "training", "training.recipe")
BLOCK = re.compile(r"^```python\n(.*?)^```", re.S | re.M)


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(DOCS.parent)))
def test_python_blocks_run(page, capsys):
    blocks = BLOCK.findall(page.read_text())
    namespace: dict = {"__name__": "__docs__"}
    for i, code in enumerate(blocks):
        try:
            exec(compile(code, f"{page.name}[block {i}]", "exec"), namespace)
        except Exception as exc:  # pragma: no cover - the message is the point
            raise AssertionError(f"{page.name} block {i} failed: {exc!r}\n{code}") from exc


def test_every_public_module_has_an_api_page():
    api = " ".join(p.read_text() for p in (DOCS / "api").glob("*.md"))
    for mod in PUBLIC_MODULES:
        assert f"::: pcreg.{mod}" in api, f"pcreg.{mod} has no API reference page"




@pytest.mark.parametrize("module", PUBLIC_MODULES)
def test_every_public_name_is_documented(module):
    """The API reference renders each name of __all__ from its docstring: none may be missing."""
    griffe = pytest.importorskip("griffe")
    import importlib

    mod = importlib.import_module(f"pcreg.{module}")
    tree = griffe.load(f"pcreg.{module}", search_paths=[str(DOCS.parent)])
    for name in mod.__all__:
        obj = tree[name]
        target = obj.final_target if obj.is_alias else obj
        assert target.docstring and target.docstring.value.strip(), f"pcreg.{module}.{name} has no docstring"


DIARY = re.compile(r"\bsessions? \d+|\bphases? \d+|\bissue \d+|\bstop \d+\b|rule set before (looking|running)|"
                   r"\bkilled at step|\bchanged at step|\bresumed exactly\b|\bruns/phase|\bend of a session|"
                   r"\bthis session\b|\blast session\b", re.I)
"""Phrases of a work diary (the history of the work belongs in the issues' closing notes)."""


def test_the_docs_and_the_weights_readme_state_results_not_history():
    pages = [*DOCS.rglob("*.md"), *(DOCS.parent / "pcreg" / "weights").glob("*/README.md"), DOCS.parent / "README.md"]
    hits = [f"{p.relative_to(DOCS.parent)}:{n}: {m.group(0)!r}" for p in pages
            for n, line in enumerate(p.read_text().splitlines(), 1) for m in DIARY.finditer(line)]
    assert not hits, "diary phrases in the docs:\n" + "\n".join(hits)


@pytest.mark.parametrize("text", ["in session 9 we", "phase 4b", "see issue 6", "the rule set before looking",
                                  "killed at step 5000", "Phase 1 (from scratch)", "Changed at step 5000 of phase 1",
                                  "resumed exactly", "--run runs/phase2c"])
def test_the_diary_pattern_catches_the_usual_phrases(text):
    assert DIARY.search(text)
