"""The Gymnasium id `lqrl/ACC-v0`, registered without importing lqrl's heavy modules.

`register_envs` adds the id to Gymnasium's registry with string entry points, so torch and the
plant load only at `gymnasium.make("lqrl/ACC-v0", ...)` (`lqrl.experiment.make_env` takes the
kwargs). It is reached three ways: the package entry point `gymnasium.envs` (Gymnasium before
1.0 loads those plugins itself); `import lqrl` or `import lqrl.envs`; and, for a fresh
interpreter that imports only gymnasium, the `lqrl-gymnasium.pth` file the install puts in
site-packages, which calls `install_hook`: a finder that waits for `gymnasium` to be imported and
registers the id right after it (no cost until then, no import of gymnasium by itself).
"""

from __future__ import annotations

import importlib.abc
import importlib.machinery
import sys
from types import ModuleType

__all__ = ["ENV_ID", "install_hook", "register_envs"]

ENV_ID = "lqrl/ACC-v0"


def register_envs() -> None:
    """Register `ENV_ID` with Gymnasium (once; a second call does nothing)."""
    import gymnasium

    if ENV_ID not in gymnasium.registry:
        gymnasium.register(
            id=ENV_ID,
            entry_point="lqrl.experiment:make_env",
            vector_entry_point="lqrl.experiment:make_vector_env",
        )


class _Loader(importlib.abc.Loader):
    """gymnasium's own loader, then `register_envs`."""

    def __init__(self, inner: importlib.abc.Loader) -> None:
        self.inner = inner

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> ModuleType | None:
        return self.inner.create_module(spec)

    def exec_module(self, module: ModuleType) -> None:
        self.inner.exec_module(module)
        register_envs()


class _Finder(importlib.abc.MetaPathFinder):
    """Finds nothing itself: wraps the loader of `gymnasium` when it is first imported."""

    def find_spec(self, name, path=None, target=None):  # type: ignore[no-untyped-def]
        if name != "gymnasium":
            return None
        sys.meta_path.remove(self)
        from importlib.util import find_spec

        spec = find_spec(name)
        if spec is not None and spec.loader is not None:
            spec.loader = _Loader(spec.loader)
        return spec


def install_hook() -> None:
    """Register `ENV_ID` as soon as gymnasium is imported (now, if it already is)."""
    if "gymnasium" in sys.modules:
        register_envs()
    elif not any(isinstance(f, _Finder) for f in sys.meta_path):
        sys.meta_path.insert(0, _Finder())
