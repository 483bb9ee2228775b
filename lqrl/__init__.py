"""lqrl: Lyapunov-aware quantum reinforcement learning for adaptive cruise control.

Importing lqrl is cheap (no torch): it only arranges for `gymnasium.make("lqrl/ACC-v0")` to work
(`lqrl.registration`). `lqrl.use_threads` sets torch's threads by the rule the commands follow
(`lqrl.threads`).
"""

from typing import Any

from lqrl.registration import install_hook

install_hook()

__all__ = ["__version__", "use_threads"]


def __getattr__(name: str) -> Any:
    # Both are looked up on first use, so that the startup hook costs no package scan or torch.
    if name == "__version__":
        from importlib.metadata import PackageNotFoundError, version

        try:
            return version("lqrl")
        except PackageNotFoundError:  # a source tree that was never installed
            return "0.0.0+unknown"
    if name == "use_threads":
        from lqrl.threads import use_threads

        return use_threads
    raise AttributeError(f"module 'lqrl' has no attribute {name!r}")
