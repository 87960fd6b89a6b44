"""Public names of a package imported from their submodules on first use (PEP 562), so that importing the package
costs only what its user touches."""
from __future__ import annotations

import importlib
import sys
from collections.abc import Callable, Mapping


def lazy_exports(package: str, exports: Mapping[str, str], on_first_use: Callable[[], None] | None = None):
    """The module ``__getattr__`` and ``__dir__`` of ``package`` whose public names ``{name: submodule}`` are imported
    when first read (then kept in the package); ``on_first_use`` runs before each such import."""
    def __getattr__(name):
        if name not in exports:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        if on_first_use is not None:
            on_first_use()
        value = getattr(importlib.import_module(f"{package}.{exports[name]}"), name)
        setattr(sys.modules[package], name, value)
        return value

    def __dir__():
        return sorted(set(vars(sys.modules[package])) | set(exports))

    return __getattr__, __dir__
