"""Every name the README's module table and the docs' home page give is importable from where they say."""

from __future__ import annotations

import dataclasses
import importlib
import inspect
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _readme_rows() -> list[tuple[list[str], list[str]]]:
    """(modules, backticked names) of each row of the README's module table."""
    rows = []
    for line in (ROOT / "README.md").read_text().splitlines():
        if line.startswith("| `pcreg."):
            module_cell, what = (c.strip() for c in line.strip("|").split("|")[:2])
            rows.append((re.findall(r"`(pcreg\.\w+)`", module_cell), re.findall(r"`([A-Za-z_][\w.]*)`", what)))
    return rows


def _resolves(name: str, modules: list, classes: list) -> bool:
    """A module attribute (dotted: an attribute path), a preset of the module, or a member/field of a class."""
    head, *rest = name.split(".")
    for module in modules:
        if hasattr(module, head):
            obj = getattr(module, head)
            for part in rest:
                if not hasattr(obj, part):
                    return False
                obj = getattr(obj, part)
            return True
        if head in getattr(module, "PRESETS", {}):
            return True
    return any(hasattr(c, head) or (dataclasses.is_dataclass(c) and head in {f.name for f in dataclasses.fields(c)})
               for c in classes)


ROWS = [row for row in _readme_rows() if row[1]]  # rows that name something


def test_the_readme_table_is_read():
    assert len(ROWS) >= 6 and any("pcreg.registration" in modules for modules, _ in ROWS)


@pytest.mark.parametrize("modules, names", ROWS, ids=[" ".join(m) for m, _ in ROWS])
def test_readme_table_names_import_from_their_module(modules, names):
    mods = [importlib.import_module(m) for m in modules]
    classes = [getattr(m, n) for m in mods for n in names if inspect.isclass(getattr(m, n, None))]
    missing = [n for n in names if not _resolves(n, mods, classes)]
    assert not missing, f"README names {missing} under {modules}, which do not have them"


def test_the_estimators_named_in_the_docs_import_from_the_top_level():
    """The README's and the home page's Registrators, and ``evaluate``, are ``pcreg.<name>`` too."""
    import pcreg

    text = (ROOT / "README.md").read_text() + (ROOT / "docs" / "index.md").read_text()
    names = set(re.findall(r"`(\w+Registrator|RegistrationPipeline)`", text)) | {"evaluate", "load"}
    assert {"MTPCRRegistrator", "VotingRegistrator", "FPFHRansacRegistrator"} <= names
    for name in sorted(names):
        assert getattr(pcreg, name) is getattr(importlib.import_module("pcreg.registration"), name), name
        assert name in pcreg.__all__ and name in dir(pcreg)
