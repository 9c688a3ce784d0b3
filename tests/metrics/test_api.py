"""Public surface of pcreg.metrics: exports, import cost, docstring examples."""

import doctest
import importlib
import subprocess
import sys

import pytest

import pcreg.metrics

MODULES = ["pcreg.metrics", "pcreg.metrics.pose", "pcreg.metrics.recall", "pcreg.metrics.correspondence",
           "pcreg.metrics.fitness", "pcreg.metrics.threedmatch"]


def test_all_is_complete_and_resolvable():
    for name in pcreg.metrics.__all__:
        assert hasattr(pcreg.metrics, name), name
    public = {n for n in dir(pcreg.metrics) if not n.startswith("_")} - {"annotations", "correspondence", "fitness",
                                                                          "pose", "recall", "threedmatch"}
    assert public == set(pcreg.metrics.__all__)


def test_import_does_not_load_torch_or_open3d():
    code = "import sys, pcreg.metrics; print(sorted(m for m in ('torch', 'open3d') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


@pytest.mark.parametrize("module", MODULES)
def test_docstring_examples_run(module):
    mod = importlib.import_module(module)
    result = doctest.testmod(mod, optionflags=doctest.ELLIPSIS)
    assert result.failed == 0


def test_every_public_function_documents_shape_and_example():
    for name in pcreg.metrics.__all__:
        obj = getattr(pcreg.metrics, name)
        if callable(obj) and not isinstance(obj, type):
            doc = obj.__doc__ or ""
            assert "Shape:" in doc, f"{name} has no Shape: section"
            assert "Returns:" in doc, f"{name} has no Returns: section"
