"""Every docstring example of the ``lps`` package runs and passes (``pytest --doctest-modules lps`` does the
same; this puts it in the plain ``pytest`` run). One test per module; ``lps.__main__`` is not imported (it
runs the CLI), and no module starts a service or opens a session at import (they do it in functions)."""

from __future__ import annotations

import doctest
import importlib
import pkgutil

import pytest

import lps

MODULES = sorted(m.name for m in pkgutil.walk_packages(lps.__path__, "lps.") if not m.name.endswith(".__main__"))


def test_modules_found():
    assert "lps.conventions" in MODULES and "lps.ros2.covariance" in MODULES and len(MODULES) > 50


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    mod = importlib.import_module(name)
    runner = doctest.DocTestRunner(verbose=False, optionflags=doctest.ELLIPSIS)  # not -v: verbose would report every example
    failed = []
    for t in doctest.DocTestFinder().find(mod, name):
        if t.examples:
            runner.run(t, out=failed.append)
    assert not failed, "".join(failed)
