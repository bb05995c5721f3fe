"""Controllers by name: the entry-point group ``fivebar_hil.controllers``, ``module:Class``, the ``[controller]``
table; every problem a one-line :class:`~controllers.errors.InputError` before the bus is opened."""
from __future__ import annotations

import importlib
import os
import sys
from collections.abc import Callable, Mapping
from importlib import metadata
from typing import Any

from controllers.errors import InputError
from fivebar_hil.config import RobotConfig
from fivebar_hil.errors import UserError

#: the entry-point group in which controllers are registered (``name = "module:Class"``)
ENTRY_POINT_GROUP = "fivebar_hil.controllers"
#: the controller a run uses when none is named
DEFAULT_CONTROLLER = "default"


def _one_line(e: BaseException) -> str:
    text = " ".join(str(e).split())
    return f"{type(e).__name__}" + (f": {text}" if text else "")


#: registered controllers already loaded in this process, by name
_LOADED: dict[str, Callable[..., Any]] = {}

#: the package's own controllers, resolved from the package itself (an installed distribution's stale
#: entry-point table cannot shadow them); other distributions add names through :data:`ENTRY_POINT_GROUP`
BUILTIN_CONTROLLERS = {
    "default": "controllers.adaptive:AdaptiveDampedController",
    "lqi": "controllers.standard:DampedRigidController",
    "pd-gravity": "controllers.standard:JointPDController",
}


def registered_controllers() -> dict[str, metadata.EntryPoint]:
    """The controllers registered in :data:`ENTRY_POINT_GROUP` by the installed distributions."""
    return {ep.name: ep for ep in metadata.entry_points(group=ENTRY_POINT_GROUP)}


def _import_module(modname: str, spec: str) -> Any:
    """Import ``modname``; a module in the current directory is found too (as ``python -m`` would)."""
    cwd = os.getcwd()
    added = cwd not in sys.path
    if added:
        sys.path.append(cwd)
    try:
        return importlib.import_module(modname)
    except ModuleNotFoundError as e:
        if e.name is not None and modname.startswith(e.name) and modname[len(e.name):][:1] in ("", "."):
            raise InputError(f"--controller {spec!r}: no module named {e.name!r} (looked on sys.path and in "
                             f"{cwd})") from None
        raise InputError(f"--controller {spec!r}: importing {modname!r} failed: {_one_line(e)}") from None
    finally:
        if added and cwd in sys.path:
            sys.path.remove(cwd)


def resolve_controller(spec: str) -> Callable[..., Any]:
    """The controller factory (a class) named by ``spec``: a registered name or ``module:Class``.

    Raises :class:`InputError` (one line) for a name not registered, a module that
    does not import or an attribute that is missing.
    """
    if not isinstance(spec, str) or not spec.strip():
        raise InputError(f"--controller {spec!r}: give a registered name or module:Class")
    spec = spec.strip()
    return _from_module(spec) if ":" in spec else _registered(spec)


def _from_module(spec: str) -> Callable[..., Any]:
    """``module:Class`` (a module on ``sys.path`` or in the current directory)."""
    modname, _, attr = spec.partition(":")
    if not modname or not attr:
        raise InputError(f"--controller {spec!r}: expected module:Class")
    try:
        mod = _import_module(modname, spec)
    except InputError:
        raise
    except Exception as e:  # noqa: BLE001 - the user's module failed while importing: one line
        raise InputError(f"--controller {spec!r}: importing {modname!r} failed: {type(e).__name__}: "
                         f"{' '.join(str(e).split())}") from None
    obj: Any = mod
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise InputError(f"--controller {spec!r}: module {modname!r} has no attribute {attr!r}")
        obj = getattr(obj, part)
    if not callable(obj):
        raise InputError(f"--controller {spec!r}: {attr!r} is not a class or factory")
    return obj


def _registered(spec: str) -> Callable[..., Any]:
    """A controller registered in :data:`ENTRY_POINT_GROUP` (loaded once per process)."""
    known = _LOADED.get(spec)
    if known is not None:                # scanning the installed distributions costs ~10 ms a time: kept
        return known
    if spec in BUILTIN_CONTROLLERS:
        factory = _from_module(BUILTIN_CONTROLLERS[spec])
        _LOADED[spec] = factory
        return factory
    eps = registered_controllers()
    if spec not in eps:
        if not eps:
            raise InputError(f"--controller {spec!r}: no controllers are registered (entry-point group "
                             f"{ENTRY_POINT_GROUP!r} is empty: reinstall the package, pip install -e .)")
        raise InputError(f"--controller {spec!r}: not a registered controller ({', '.join(sorted(eps))}) "
                         "nor module:Class")
    try:
        factory = eps[spec].load()
    except Exception as e:  # noqa: BLE001 - a broken registration: one line
        raise InputError(f"--controller {spec!r}: loading {eps[spec].value!r} failed: {type(e).__name__}: "
                         f"{' '.join(str(e).split())}") from None
    _LOADED[spec] = factory
    return factory


def load_controller(spec: str, params: Mapping[str, Any] | None = None) -> Any:
    """An instance of the controller ``spec`` built with ``params`` (keyword arguments); one-line errors."""
    factory = resolve_controller(spec)
    try:
        ctl = factory(**dict(params or {}))
    except (InputError, UserError) as e:
        raise InputError(f"controller {spec!r}: {e}") from None
    except (TypeError, ValueError) as e:
        raise InputError(f"controller {spec!r}: bad parameters {dict(params or {})!r}: "
                         f"{' '.join(str(e).split())}") from None
    if not callable(getattr(ctl, "step", None)):
        raise InputError(f"controller {spec!r}: {type(ctl).__name__} has no step(cycle) method")
    return ctl


def controller_choice(cfg: RobotConfig, controller: str | None = None,
                      controller_params: Mapping[str, Any] | None = None, damping: bool = True) -> tuple[str, dict]:
    """(name, parameters) of a run's controller: the option (``controller``, ``controller_params``) over the
    config's ``[controller]`` table.

    The table's parameters go with the table's controller only; ``damping = False``
    (``--no-damping``) is a parameter of the controllers that have a damping option
    (:func:`has_damping_option`); for any other it is a one-line InputError.
    """
    choice = cfg.controller
    name = controller or choice.name or DEFAULT_CONTROLLER
    same = controller is None or controller == (choice.name or DEFAULT_CONTROLLER)
    params = dict(controller_params) if controller_params is not None else (dict(choice.params) if same else {})
    if not damping:
        if not has_damping_option(name):
            raise InputError(f"--no-damping: controller {name!r} has no damping option (it does not damp the "
                             "link's vibration; run it without --no-damping)")
        params["damping"] = False
    return name, params


def has_damping_option(spec: str) -> bool:
    """Whether the controller ``spec`` takes a ``damping`` parameter (``--no-damping`` turns its damping off)."""
    import inspect

    factory = resolve_controller(spec)
    try:
        sig = inspect.signature(factory)
    except (TypeError, ValueError):
        return False
    return "damping" in sig.parameters


