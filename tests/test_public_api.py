"""Every public callable of the packages has a numpydoc docstring.

Public names are those a package lists: ``__all__``, which the lazy_loader stubs
(``__init__.pyi``) of heapseg, ptv, kinematics, species and segregation define, and the
``__init__.py`` of model and imaging.  A docstring must open with a one-line summary
(followed by a blank line or nothing) and, when the callable takes parameters, hold a
numpydoc ``Parameters`` section (a class: ``Parameters`` or ``Attributes``); a class's
parameters are those of its constructor.
"""

import importlib
import inspect

import pytest

PACKAGES = ("heapseg", "heapseg.ptv", "heapseg.kinematics", "heapseg.species", "heapseg.segregation",
            "heapseg.model", "heapseg.imaging")


def _public_callables():
    for pkg in PACKAGES:
        mod = importlib.import_module(pkg)
        for name in mod.__all__:
            obj = getattr(mod, name)
            if callable(obj) and not inspect.ismodule(obj):
                yield pytest.param(obj, id=f"{pkg}.{name}")


def _parameters(obj) -> list[str]:
    try:
        sig = inspect.signature(obj)
    except (TypeError, ValueError):  # builtin exception classes: no Python signature
        return []
    return [p for p in sig.parameters if p not in ("self", "cls")]


def test_the_packages_list_public_callables():
    # the parametrised test below would pass vacuously on an empty list
    assert len(list(_public_callables())) > 100


@pytest.mark.parametrize("obj", list(_public_callables()))
def test_public_callable_has_numpydoc_docstring(obj):
    doc = inspect.getdoc(obj)
    assert doc and doc.strip(), "no docstring"
    lines = doc.splitlines()
    assert lines[0].strip(), "the docstring does not open with a summary line"
    assert len(lines) == 1 or not lines[1].strip(), "the summary is not one line followed by a blank line"
    params = _parameters(obj)
    if params:
        # a dataclass's fields may be documented as its Attributes (numpydoc)
        sections = ("\nParameters\n----------\n", "\nAttributes\n----------\n") if inspect.isclass(obj) else (
            "\nParameters\n----------\n",)
        assert any(sec in doc for sec in sections), f"takes {', '.join(params)} but has no Parameters section"
