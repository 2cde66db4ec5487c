"""Every public parameter is documented and typed (in the style of python-control's
docstring test): for each function in ``tolalloc.__all__``, and each exported
class's constructor and public methods, every parameter of the signature appears
in the numpydoc ``Parameters`` section (numpydoc's own parser reads it), and
public functions state what they return and carry type hints."""

from __future__ import annotations

import dataclasses
import inspect

import pytest
from numpydoc.docscrape import NumpyDocString

import tolalloc

#: Names whose documentation another module's owner is finishing; they must not
#: hold the check back, and they pass it once documented (strict=False).
PENDING: dict[str, str] = {}


def exported(kind):
    for name in sorted(tolalloc.__all__):
        obj = getattr(tolalloc, name)
        if kind(obj):
            yield name, obj


FUNCTIONS = list(exported(inspect.isfunction))
CLASSES = list(exported(inspect.isclass))


def documented_names(doc: str | None, *sections: str) -> set[str]:
    """Names in the given numpydoc sections; ``budget_x, budget_y : float`` gives both."""
    parsed = NumpyDocString(inspect.cleandoc(doc or ""))
    names = set()
    for section in sections:
        for item in parsed[section]:
            for part in item.name.split(","):
                names.add(part.strip().lstrip("*"))
    return names


def public_parameters(fn, skip_first=False) -> list[inspect.Parameter]:
    params = list(inspect.signature(fn).parameters.values())
    if skip_first:
        params = params[1:]
    return [p for p in params if p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)]


def param(name):
    owner = name.split(".")[0]
    pending = PENDING.get(name, PENDING.get(owner))
    marks = [pytest.mark.xfail(reason=pending, strict=False)] if pending else []
    return pytest.param(name, id=name, marks=marks)


@pytest.mark.parametrize("name", [param(n) for n, _ in FUNCTIONS])
def test_every_parameter_of_a_public_function_is_documented(name):
    fn = getattr(tolalloc, name)
    documented = documented_names(fn.__doc__, "Parameters")
    missing = [p.name for p in public_parameters(fn) if p.name not in documented]
    assert missing == [], f"{name}: undocumented parameters {missing}"
    extra = documented - {p.name for p in public_parameters(fn)}
    assert extra == set(), f"{name}: documents parameters it does not take: {extra}"
    assert NumpyDocString(inspect.cleandoc(fn.__doc__))["Returns"], f"{name}: no Returns"


@pytest.mark.parametrize("name", [param(n) for n, _ in FUNCTIONS])
def test_every_public_function_is_typed(name):
    signature = inspect.signature(getattr(tolalloc, name))
    untyped = [p.name for p in signature.parameters.values() if p.annotation is p.empty]
    assert untyped == [], f"{name}: parameters without a type hint {untyped}"
    assert signature.return_annotation is not signature.empty, f"{name}: no return type"


def constructor_doc(cls):
    """The docstring that documents ``cls(...)``: that of the class defining ``__init__``."""
    for klass in cls.__mro__:
        if "__init__" in vars(klass):
            return klass.__doc__, klass
    return cls.__doc__, cls


@pytest.mark.parametrize("name", [param(n) for n, _ in CLASSES])
def test_every_constructor_parameter_is_documented(name):
    cls = getattr(tolalloc, name)
    doc, owner = constructor_doc(cls)
    # A dataclass's fields are its constructor's parameters, documented as Attributes.
    sections = ("Parameters", "Attributes") if dataclasses.is_dataclass(owner) else ("Parameters",)
    documented = documented_names(doc, *sections)
    params = public_parameters(owner.__init__, skip_first=True)
    missing = [p.name for p in params if p.name not in documented]
    assert missing == [], f"{name}: undocumented constructor parameters {missing}"


def public_methods():
    for cls_name, cls in CLASSES:
        if issubclass(cls, BaseException):
            continue
        for name, member in vars(cls).items():
            if name.startswith("_") or not inspect.isfunction(member):
                continue
            if len(public_parameters(member, skip_first=True)):
                yield param(f"{cls_name}.{name}")


@pytest.mark.parametrize("name", list(public_methods()))
def test_every_parameter_of_a_public_method_is_documented(name):
    cls_name, method = name.split(".")
    fn = vars(getattr(tolalloc, cls_name))[method]
    documented = documented_names(fn.__doc__, "Parameters")
    missing = [p.name for p in public_parameters(fn, True) if p.name not in documented]
    assert missing == [], f"{name}: undocumented parameters {missing}"


def test_the_check_fails_on_an_undocumented_parameter():
    def documented(a: int, b: int) -> int:
        """Sum.

        Parameters
        ----------
        a : int
            First.

        Returns
        -------
        int
        """

    assert documented_names(documented.__doc__, "Parameters") == {"a"}
    missing = [p.name for p in public_parameters(documented) if p.name not in {"a"}]
    assert missing == ["b"]
    assert documented_names(
        "Doc.\n\nParameters\n----------\nx, y : float\n    Both.\n", "Parameters"
    ) == {
        "x",
        "y",
    }
