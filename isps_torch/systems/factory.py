"""Loading user systems: ``system: {factory: "path/to/file.py:make_system", ...}`` (SPEC §11)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from typing import Any

from .base import StrictFeedbackSystem


class SystemFactoryError(ValueError):
    """A factory reference that cannot be loaded or that does not return a :class:`StrictFeedbackSystem`."""


def load_factory(ref: str, *, base_dir: str | Path | None = None):
    """Resolve ``"path/to/file.py:function"`` (relative paths against ``base_dir``) to the callable."""
    if ":" not in ref:
        raise SystemFactoryError(f"system.factory must look like 'path/to/file.py:function', got {ref!r}")
    path_str, func_name = ref.rsplit(":", 1)
    path = Path(path_str).expanduser()
    if not path.is_absolute() and base_dir is not None and not path.exists():
        path = Path(base_dir) / path
    if not path.is_file():
        raise SystemFactoryError(f"system.factory: file {str(path)!r} does not exist")
    mod_name = f"_isps_user_system_{abs(hash(str(path.resolve())))}"
    spec = importlib.util.spec_from_file_location(mod_name, path)
    if spec is None or spec.loader is None:
        raise SystemFactoryError(f"system.factory: cannot import {str(path)!r}")
    module = importlib.util.module_from_spec(spec)
    sys.modules[mod_name] = module
    try:
        spec.loader.exec_module(module)
    except Exception as exc:  # noqa: BLE001 - the user's file: say which one failed
        raise SystemFactoryError(f"system.factory: importing {str(path)!r} failed: {exc!r}") from exc
    func = getattr(module, func_name, None)
    if func is None or not callable(func):
        raise SystemFactoryError(f"system.factory: {str(path)!r} has no callable {func_name!r}")
    return func


def build_from_factory(
    ref: str, kwargs: dict[str, Any] | None = None, *, base_dir=None
) -> StrictFeedbackSystem:
    """Call the factory with ``kwargs`` and check that it returns a :class:`StrictFeedbackSystem`."""
    func = load_factory(ref, base_dir=base_dir)
    try:
        system = func(**(kwargs or {}))
    except (TypeError, ValueError) as exc:
        raise SystemFactoryError(f"system.factory {ref!r} raised: {exc}") from exc
    if not isinstance(system, StrictFeedbackSystem):
        raise SystemFactoryError(
            f"system.factory {ref!r} must return a StrictFeedbackSystem, got {type(system).__name__}"
        )
    return system
