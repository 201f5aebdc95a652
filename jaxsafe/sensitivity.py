"""Moved to `jaxsafe.bench.sensitivity` (the experiments layer); this name keeps working.

Every public name of `jaxsafe.bench.sensitivity` is available here, loaded on first use
(PEP 562), e.g. `from jaxsafe import sensitivity as se; se.sweep(...)`.
"""

import importlib
from typing import Any

_HOME = "jaxsafe.bench.sensitivity"


def __getattr__(name: str) -> Any:
    module = importlib.import_module(_HOME)
    try:
        return getattr(module, name)
    except AttributeError:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}") from None


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(importlib.import_module(_HOME).__all__))
