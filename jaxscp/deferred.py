"""JAX imported only when a computation needs it: set-up and pytree registrations that run
when `jax` is first imported (at once if it already is), and cvxpy imported without the
optional solver probe that would import JAX."""

from __future__ import annotations

import contextlib
import importlib.abc
import importlib.util
import sys
import threading
from collections.abc import Callable, Iterator
from types import ModuleType
from typing import Any, TypeVar

T = TypeVar("T", bound=type)

_lock = threading.RLock()
_pending: list[Callable[[ModuleType], Any]] = []  # run, in order, once `jax` is imported


class _Loader(importlib.abc.Loader):
    """jax's own loader, then the pending callbacks with the finished module."""

    def __init__(self, loader: importlib.abc.Loader) -> None:
        self.loader = loader

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> ModuleType | None:
        return self.loader.create_module(spec)

    def exec_module(self, module: ModuleType) -> None:
        module.__loader__ = module.__spec__.loader = self.loader
        self.loader.exec_module(module)
        _run_pending(module)


class _Finder(importlib.abc.MetaPathFinder):
    """Finds `jax` as the finders after it do, and wraps its loader."""

    def find_spec(self, name: str, path: Any, target: Any = None) -> Any:
        if name != "jax":
            return None
        for finder in list(sys.meta_path):
            find = getattr(finder, "find_spec", None)
            spec = None if finder is self or find is None else find(name, path, target)
            if spec is not None:
                if spec.loader is not None:
                    spec.loader = _Loader(spec.loader)
                return spec
        return None


_finder = _Finder()


def _run_pending(jax: ModuleType) -> None:
    with _lock:
        if _finder in sys.meta_path:
            sys.meta_path.remove(_finder)
        callbacks = list(_pending)
        _pending.clear()
    for callback in callbacks:
        callback(jax)


def on_jax_import(callback: Callable[[ModuleType], Any]) -> None:
    """Call `callback(jax)` now if JAX is imported, else right after its first import."""
    with _lock:
        jax = sys.modules.get("jax")
        if jax is None:
            _pending.append(callback)
            if _finder not in sys.meta_path:
                sys.meta_path.insert(0, _finder)
            return
    callback(jax)


def pytree(cls: T) -> T:
    """Class decorator: `jax.tree_util.register_dataclass(cls)`, once JAX is imported."""
    on_jax_import(lambda jax: jax.tree_util.register_dataclass(cls))
    return cls


class _Refuse(importlib.abc.MetaPathFinder):
    """Makes `import <name>` raise ModuleNotFoundError."""

    def __init__(self, name: str) -> None:
        self.name = name

    def find_spec(self, name: str, path: Any, target: Any = None) -> None:
        if name == self.name:
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)


@contextlib.contextmanager
def _refused(name: str) -> Iterator[None]:
    finder = _Refuse(name)
    sys.meta_path.insert(0, finder)
    try:
        yield
    finally:
        sys.meta_path.remove(finder)


def import_cvxpy() -> ModuleType:
    """cvxpy, without importing JAX: at import cvxpy probes every solver it knows, and its probe
    of MPAX (a JAX-based QP solver) imports `jax` before `mpax`. Where mpax is not installed
    that probe fails either way, so it is made to fail before JAX loads; the installed
    solvers are the same."""
    if "cvxpy" in sys.modules or "jax" in sys.modules or importlib.util.find_spec("mpax"):
        import cvxpy

        return cvxpy
    with _refused("jax"):
        import cvxpy
    return cvxpy
