"""One-version deprecation of functions that shared their module's name.

``roacompare.certify`` and ``roacompare.pso`` were functions exported by the package that
shadowed their modules (``import roacompare.certify as m`` gave the function). The
modules now keep their names and the functions new ones; for one version the module
object itself stays callable with a :class:`DeprecationWarning`.
"""

from __future__ import annotations

import sys
import types
import warnings


def callable_module(name: str, func, old: str, new: str) -> None:
    """Make the module ``name`` callable as ``func``, warning that ``old`` is ``new`` now."""

    class _Callable(types.ModuleType):
        def __call__(self, *args, **kwargs):
            warnings.warn(f"{old} is deprecated; use {new}", DeprecationWarning, stacklevel=2)
            return func(*args, **kwargs)

    sys.modules[name].__class__ = _Callable
