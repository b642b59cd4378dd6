"""The public API at the top of ``toolkit``: every advertised name resolves, lazily."""

from __future__ import annotations

import subprocess
import sys

import toolkit


def test_every_public_name_resolves():
    for name in toolkit.__all__:
        assert getattr(toolkit, name) is not None, name


def test_public_names_are_the_definitions():
    from toolkit.methods.base import Method
    from toolkit.sim.loop import run

    assert toolkit.Method is Method and toolkit.run is run


def test_import_is_lazy():
    code = "import sys, toolkit; print('casadi' in sys.modules, 'pinocchio' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]


def test_unknown_name_raises_attribute_error():
    try:
        toolkit.no_such_name  # noqa: B018
    except AttributeError as e:
        assert "no_such_name" in str(e)
    else:
        raise AssertionError("expected AttributeError")


def test_all_lists_exactly_the_public_names():
    assert set(toolkit.__all__) == {"__version__", *toolkit._PUBLIC}


def test_the_example_plugin_imports_only_the_public_api():
    import ast
    from pathlib import Path

    src = Path(__file__).resolve().parents[1] / "examples" / "rcmkit-dls" / "rcmkit_dls.py"
    mods = {n.module for n in ast.walk(ast.parse(src.read_text())) if isinstance(n, ast.ImportFrom)}
    assert {m for m in mods if m and m.startswith("toolkit")} == {"toolkit"}
