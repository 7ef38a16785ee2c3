"""One way to name an AV planner: a spec string, turned into a planner by :func:`load`.

Specs:

- ``idm``: :class:`~marl_edit.planners.IDMPlanner` (batched IDM/MOBIL);
- ``log``: :class:`~marl_edit.planners.LogFollowingPlanner` (follows the AV's own log);
- ``ppo``: :class:`~marl_edit.planners.ppo.PPOPlanner` with the shipped weights (an rsl-rl PPO
  meta-action driver, ``marl-edit pretrain planner-ppo``);
- ``il``: the shipped imitation driver (:mod:`marl_edit.planners.imitation`,
  ``marl-edit pretrain planner-il``);
- ``package.module:ClassName``: a class importable from ``sys.path``;
- ``path/to/file.py:ClassName``: a class in a Python file (relative to the working folder).

A class named by module or file is a plug-in (:mod:`marl_edit.planners.plugin`): constructed
without arguments and wrapped in a :class:`~marl_edit.planners.plugin.CheckedPlanner`, so its
failures make invalid drives instead of errors, and a call of it past its time limit stops the
job. A spec that cannot give a planner (an unknown name, a missing file, module or class, a
class that needs arguments or has no callable ``act``, an import or ``__init__`` that raises
anything: an exception, ``sys.exit()``, a ``KeyboardInterrupt`` of its own) raises
:class:`PlannerSpecError` naming the spec, before any simulation starts; the user's Ctrl-C
while it loads propagates (:func:`~marl_edit.planners.containment.contain`).
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import sys
from collections.abc import Callable
from pathlib import Path

from marl_edit.errors import InputError, MarlEditError
from marl_edit.planners.containment import contain
from marl_edit.planners.plugin import CheckedPlanner
from marl_edit.sim.planner import Planner


class PlannerSpecError(InputError):
    """A planner spec names no usable planner; the message names the spec."""


def _idm(device: str):
    from marl_edit.planners.idm import IDMPlanner

    return IDMPlanner()


def _log(device: str):
    from marl_edit.planners.log_following import LogFollowingPlanner

    return LogFollowingPlanner()


def _ppo(device: str):
    from marl_edit.planners.ppo import default

    return default(device)


def _il(device: str):
    from marl_edit.planners.imitation import default

    return default(device=device)


BUILTINS: dict[str, Callable[[str], Planner] | None] = {
    "idm": _idm,
    "log": _log,
    "ppo": _ppo,
    "il": _il,
}
"""Built-in planner names -> a factory of a fresh planner on a device; None = registered, not
available yet."""

SPEC_HELP = "idm | log | ppo | il | package.module:ClassName | path/to/file.py:ClassName"
"""The spec forms, for messages and config docstrings."""


def _import_file(spec: str, path_text: str):
    path = Path(path_text).expanduser()
    if not path.is_file():
        raise PlannerSpecError(f"planner {spec!r}: no such file {path}")
    path = path.resolve()
    digest = hashlib.sha1(str(path).encode()).hexdigest()[:12]
    name = f"marl_edit_planner_plugin_{path.stem}_{digest}"  # unique per file
    if name in sys.modules:
        return sys.modules[name]
    module_spec = importlib.util.spec_from_file_location(name, path)
    if module_spec is None or module_spec.loader is None:
        raise PlannerSpecError(f"planner {spec!r}: {path} cannot be imported as Python")
    module = importlib.util.module_from_spec(module_spec)
    sys.modules[name] = module
    try:
        e = contain(module_spec.loader.exec_module, module).error
    except BaseException:  # the user's Ctrl-C
        sys.modules.pop(name, None)
        raise
    if e is not None:
        sys.modules.pop(name, None)
        raise PlannerSpecError(
            f"planner {spec!r}: importing {path} raised {type(e).__name__}: {e}"
        ) from e
    return module


def _import_module(spec: str, name: str):
    call = contain(importlib.import_module, name)
    e = call.error
    if e is None:
        return call.value
    if isinstance(e, ModuleNotFoundError):
        if e.name is not None and name.startswith(e.name):
            raise PlannerSpecError(f"planner {spec!r}: no module named {name!r}") from None
        raise PlannerSpecError(f"planner {spec!r}: importing {name} raised {e}") from e
    raise PlannerSpecError(
        f"planner {spec!r}: importing {name} raised {type(e).__name__}: {e}"
    ) from e


def plugin_class(spec: str) -> type:
    """The class a ``module:Class`` or ``file.py:Class`` spec names (imported, not built)."""
    where, sep, cls_name = spec.rpartition(":")
    if not sep or not where or not cls_name.isidentifier():
        raise PlannerSpecError(f"planner {spec!r}: expected {SPEC_HELP}")
    is_file = where.endswith(".py") or "/" in where or "\\" in where
    module = _import_file(spec, where) if is_file else _import_module(spec, where)
    cls = getattr(module, cls_name, None)
    if cls is None:
        raise PlannerSpecError(f"planner {spec!r}: {where} has no class {cls_name!r}")
    if not isinstance(cls, type):
        raise PlannerSpecError(f"planner {spec!r}: {where}.{cls_name} is not a class")
    if not callable(getattr(cls, "act", None)):
        raise PlannerSpecError(f"planner {spec!r}: class {cls_name} has no callable act(obs)")
    return cls


def load(spec: str, device: str = "cpu", time_limit_s: float | None = None) -> Planner:
    """A fresh planner for ``spec`` (module docstring): a built-in one as is, a plug-in class
    constructed without arguments and wrapped in a :class:`CheckedPlanner`.

    ``device``: where a learned planner puts its weights (built-ins and plug-ins act on the
    device of the observation they get). ``time_limit_s``: a plug-in's limit per ``act`` /
    ``reset`` call [s] (None: its class's ``time_limit_s``, else
    :data:`~marl_edit.planners.containment.DEFAULT_TIME_LIMIT_S`; built-ins are not timed).
    Raises :class:`PlannerSpecError` naming the spec.
    """
    if not isinstance(spec, str) or not spec.strip():
        raise PlannerSpecError(f"planner: expected {SPEC_HELP}, got {spec!r}")
    spec = spec.strip()
    if spec in BUILTINS:
        factory = BUILTINS[spec]
        if factory is None:
            raise PlannerSpecError(f"planner {spec!r} is not available yet")
        try:
            return factory(device)
        except MarlEditError as e:  # e.g. missing or corrupt shipped weights, naming the file
            raise PlannerSpecError(f"planner {spec!r}: {e}") from None
    if ":" not in spec:
        raise PlannerSpecError(
            f"planner {spec!r}: not a built-in planner ({', '.join(BUILTINS)}) nor a "
            "module:Class or file.py:Class"
        )
    cls = plugin_class(spec)
    built = contain(cls)
    if built.error is not None:
        e = built.error
        raise PlannerSpecError(
            f"planner {spec!r}: {cls.__name__}() cannot be constructed without arguments "
            f"({type(e).__name__}: {e})"
        ) from e
    try:  # an unknown action_kind or time limit fails here, not mid-drive
        return CheckedPlanner(built.value, spec, time_limit_s)
    except InputError as e:
        raise PlannerSpecError(str(e)) from None


def resolve(planner, device: str = "cpu") -> tuple[Planner, str]:
    """(planner, spec) for a spec string (:func:`load`) or a planner object: one of the
    package's planners as is, a :class:`CheckedPlanner` as is, any other object with
    ``act(obs)`` wrapped in a :class:`CheckedPlanner` (its failures flagged per row, never
    fatal; a call past its ``time_limit_s`` stops the job). The spec of an object is
    ``module:Class`` of its class."""
    if isinstance(planner, str):
        spec = planner.strip()
        return load(spec, device), spec
    if isinstance(planner, CheckedPlanner):
        return planner, planner.spec
    cls = type(planner)
    spec = f"{cls.__module__}:{cls.__qualname__}"
    if cls.__module__.startswith("marl_edit.planners."):
        return planner, spec
    try:
        return CheckedPlanner(planner, spec), spec
    except InputError as e:
        raise PlannerSpecError(str(e)) from None


def check_planner(field: str, spec: str | None) -> None:
    """A config's planner spec (``idm``, ``log``, ``module:Class``, ``file.py:Class``; see
    :func:`load`) must give a planner: the loader builds one now, so an unknown name, a missing
    file or class, or a class without ``act`` is a config error naming the field and spec
    before any work starts. None passes (a job's "default planner")."""
    from marl_edit.config import ConfigError

    if spec is None:
        return
    if not isinstance(spec, str):
        raise ConfigError(f"{field}: expected a planner spec string, got {spec!r}")
    try:
        load(spec)
    except PlannerSpecError as e:  # its message names the spec: "planner 'x': ..."
        raise ConfigError(str(e) if field == "planner" else f"{field}: {e}") from None
