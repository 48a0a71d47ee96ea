"""Package names loaded on first use: a package lists which submodule holds each public name, and the
submodule (with torch, or a format library) is imported only when the name is first read, so that
importing the package, or a torch-free part of it, stays light (tests/test_import_weight.py)."""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable
from typing import Any


def lazy_exports(package: str, exports: dict[str, str]) -> Callable[[str], Any]:
    """The ``__getattr__`` of ``package``: ``exports`` maps a name to the submodule that defines it;
    a name once read is kept in the package's namespace, so later reads do not come here."""

    def load(name: str) -> Any:
        module = exports.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(f"{package}.{module}"), name)
        setattr(sys.modules[package], name, value)
        return value

    return load
