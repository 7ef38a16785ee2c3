"""Typed, frozen config dataclasses loaded from YAML.

``load_config(path, cls)`` builds ``cls`` (a dataclass, possibly nested) from a YAML mapping:
unknown keys are rejected with their dotted path named, enums are built from their values,
lists become tuples, and each dataclass's own ``__post_init__`` runs its cross-field checks.
A key given twice in one mapping is refused naming the file, the key and both lines (PyYAML
would silently keep the last one); anchors, aliases and ``<<`` merge keys work as usual.

Dotted overrides (``traffic.density=[1, 2]``, as typed on a command line) are applied to the
raw mapping before it is built: :func:`parse_override` splits one token, :func:`apply_overrides`
checks each key against the dataclass's fields and sets it.

This module is the base layer: it imports nothing from ``marl_edit`` but ``errors``.
"""

from __future__ import annotations

import dataclasses
import enum
import os
import types
import typing
from collections.abc import Iterable, Mapping
from pathlib import Path

import yaml

from marl_edit.errors import MarlEditError, short_repr

MERGE_TAG = "tag:yaml.org,2002:merge"


class ConfigError(MarlEditError):
    """A config file or value is wrong; the message names the file and the key."""


# ----------------------------------------------------------------------------- YAML
MAX_EXPANDED_NODES = 100_000
"""Nodes a config's YAML may expand to, aliases (``*name``) counted each time they are used: a
few hundred bytes of nested aliases expand to gigabytes (the "billion laughs"); every config
here has a few hundred."""


class UniqueKeyLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` that refuses a key repeated in one mapping.

    Each mapping node's own keys are checked once, before PyYAML's ``flatten_mapping`` copies
    merged (``<<``) keys into it, so a key that overrides a merged one is not a duplicate.
    """

    def __init__(self, stream):
        super().__init__(stream)
        self._checked: set[int] = set()

    def _check_unique(self, node: yaml.MappingNode) -> None:
        if id(node) in self._checked:
            return
        self._checked.add(id(node))
        first_line: dict = {}
        for key_node, _ in node.value:
            if key_node.tag == MERGE_TAG:
                continue
            key = self.construct_object(key_node, deep=True)
            try:
                hash(key)
            except TypeError:
                continue  # SafeConstructor reports unhashable keys itself
            line = key_node.start_mark.line + 1
            if key in first_line:
                raise ConfigError(
                    f"duplicate key '{key}' at line {line} (first given at line {first_line[key]})"
                )
            first_line[key] = line

    def flatten_mapping(self, node):
        self._check_unique(node)
        for key_node, value_node in node.value:  # merge sources are flattened (mutated) next
            if key_node.tag == MERGE_TAG:
                subs = (
                    value_node.value if isinstance(value_node, yaml.SequenceNode) else [value_node]
                )
                for sub in subs:
                    if isinstance(sub, yaml.MappingNode):
                        self._check_unique(sub)
        super().flatten_mapping(node)

    def construct_mapping(self, node, deep=False):
        if isinstance(node, yaml.MappingNode):
            self._check_unique(node)
        return super().construct_mapping(node, deep=deep)


def expanded_size(node, limit: int = MAX_EXPANDED_NODES) -> int:
    """Nodes of a composed YAML document with every alias expanded where it is used (a node
    reached twice counts twice), computed once per distinct node; stops past ``limit``."""
    sizes: dict[int, int] = {}

    def size(n) -> int:
        if id(n) in sizes:
            return sizes[id(n)]
        total = 1
        if isinstance(n, yaml.SequenceNode):
            kids = n.value
        elif isinstance(n, yaml.MappingNode):
            kids = [x for pair in n.value for x in pair]
        else:
            kids = []
        for k in kids:
            total += size(k)
            if total > limit:
                break
        sizes[id(n)] = total
        return total

    return 0 if node is None else size(node)


def parse_yaml(text: str):
    """``yaml.safe_load`` with duplicate keys refused (:class:`ConfigError` naming the line) and
    the document's expanded size bounded (:data:`MAX_EXPANDED_NODES`)."""
    loader = UniqueKeyLoader(text)
    try:
        node = loader.get_single_node()
        n = expanded_size(node)
        if n > MAX_EXPANDED_NODES:
            raise ConfigError(
                f"the YAML expands to more than {MAX_EXPANDED_NODES} nodes (aliases counted where "
                "they are used); a config needs a few hundred"
            )
        return None if node is None else loader.construct_document(node)
    finally:
        loader.dispose()


def load_yaml(path: str | os.PathLike) -> dict:
    """The top-level mapping of YAML file ``path``; errors name the file (and key, line)."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise ConfigError(f"{path}: cannot read config ({e.strerror or e})") from None
    if b"\x00" in raw:  # UTF-16/32 text or a binary file (an image, an archive, a checkpoint)
        raise ConfigError(
            f"{path}: not a YAML text file (it holds a NUL byte at offset {raw.index(0)}: "
            "binary, or UTF-16 text; save it as UTF-8)"
        )
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ConfigError(
            f"{path}: not a YAML text file (byte {raw[e.start]:#04x} at offset {e.start} is not "
            "UTF-8; save it as UTF-8)"
        ) from None
    try:
        data = parse_yaml(text)
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: not valid YAML ({e})") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: top level must be a mapping, got {type(data).__name__}")
    return data


# ----------------------------------------------------------------------------- building
def _convert(value, tp, where: str):
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is typing.Any:
        return value
    if origin is typing.Annotated:
        return _convert(value, args[0], where)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _convert(value, a, where)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(errors[0] if errors else f"{where}: bad value {short_repr(value)}")
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise ConfigError(
                f"{where}: expected a mapping for {tp.__name__}, got {short_repr(value)}"
            )
        return build(tp, value, where)
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        if isinstance(value, tp):
            return value
        if isinstance(value, bool):  # YAML 1.1 reads off / no / on / yes as booleans
            words = ("off", "no", "false") if not value else ("on", "yes", "true")
            value = next((w for w in words if w in {m.value for m in tp}), value)
        try:
            return tp(value)
        except ValueError:
            known = ", ".join(repr(m.value) for m in tp)
            raise ConfigError(
                f"{where}: unknown value {short_repr(value)}; expected one of {known}"
            ) from None
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where}: expected a list, got {short_repr(value)}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        if len(args) != len(value):
            raise ConfigError(
                f"{where}: expected {len(args)} items, got {len(value)}: {short_repr(value)}"
            )
        return tuple(
            _convert(v, a, f"{where}[{i}]")
            for i, (v, a) in enumerate(zip(value, args, strict=True))
        )
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true/false, got {short_repr(value)}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {short_repr(value)}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where}: expected a number, got {short_repr(value)}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {short_repr(value)}")
        return value
    return value


def build(cls, data: Mapping, where: str = ""):
    """Build dataclass ``cls`` from a mapping, rejecting unknown keys (named by dotted path)."""
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = [k for k in data if k not in fields]
    if unknown:
        key = f"{where}.{unknown[0]}" if where else unknown[0]
        raise ConfigError(f"unknown key '{key}' (known: {', '.join(fields)})")
    kwargs = {}
    for k, v in data.items():
        kwargs[k] = _convert(v, hints[k], f"{where}.{k}" if where else k)
    try:
        return cls(**kwargs)
    except (ValueError, TypeError) as e:
        raise ConfigError(f"{where or cls.__name__}: {e}") from None


# ----------------------------------------------------------------------------- overrides
def parse_override(token: str) -> tuple[str, object]:
    """``"traffic.density=[1, 2]"`` -> ``("traffic.density", [1, 2])``; the value is YAML."""
    key, sep, text = token.partition("=")
    key = key.strip()
    if not sep or not key or any(not part.isidentifier() for part in key.split(".")):
        raise ConfigError(
            f"override {short_repr(token)} is not key=value (e.g. seed=3 or traffic.n_agents=8)"
        )
    try:
        return key, parse_yaml(text)
    except (ConfigError, yaml.YAMLError) as e:
        raise ConfigError(f"override {short_repr(token)}: value is not valid YAML ({e})") from None


def _dataclass_of(tp):
    """The dataclass inside ``tp`` (itself, ``X | None`` or ``Annotated[X, ...]``), else None."""
    if dataclasses.is_dataclass(tp):
        return tp
    if typing.get_origin(tp) in (typing.Union, types.UnionType, typing.Annotated):
        for a in typing.get_args(tp):
            if dataclasses.is_dataclass(a):
                return a
    return None


def check_key(cls, key: str) -> None:
    """Refuse a dotted ``key`` that is not a field path of dataclass ``cls``, naming it."""
    parts = key.split(".")
    cur = cls
    for i, part in enumerate(parts):
        names = [f.name for f in dataclasses.fields(cur) if f.init]
        if part not in names:
            raise ConfigError(
                f"unknown key '{key}' (known at '{'.'.join(parts[:i]) or cls.__name__}': {', '.join(names)})"
            )
        if i < len(parts) - 1:
            sub = _dataclass_of(typing.get_type_hints(cur)[part])
            if sub is None:
                raise ConfigError(
                    f"unknown key '{key}' ('{'.'.join(parts[: i + 1])}' is not a section)"
                )
            cur = sub


def apply_overrides(cls, data: Mapping, overrides: Iterable[tuple[str, object]]) -> dict:
    """A copy of ``data`` with each dotted ``(key, value)`` set; keys checked against ``cls``."""
    out = _deep_copy(data)
    for key, value in overrides:
        check_key(cls, key)
        parts = key.split(".")
        cur = out
        for part in parts[:-1]:
            nxt = cur.get(part)
            if not isinstance(nxt, dict):
                nxt = {}
                cur[part] = nxt
            cur = nxt
        cur[parts[-1]] = value
    return out


def _deep_copy(d: Mapping) -> dict:
    return {k: _deep_copy(v) if isinstance(v, Mapping) else v for k, v in d.items()}


# ----------------------------------------------------------------------------- entry points
def load_config(
    path: str | os.PathLike | None,
    cls,
    overrides: Iterable[tuple[str, object]] = (),
):
    """Read YAML ``path`` (None: only the defaults) into dataclass ``cls``, then apply dotted
    ``overrides``. Errors name the file and key, or ``command line`` for an override."""
    data: dict = {}
    if path is not None:
        data = load_yaml(path)
        try:
            base = build(cls, data)
        except ConfigError as e:
            raise ConfigError(f"{path}: {e}") from None
    overrides = list(overrides)
    if not overrides:
        return base if path is not None else build(cls, {})
    try:
        return build(cls, apply_overrides(cls, data, overrides))
    except ConfigError as e:
        raise ConfigError(f"command line: {e}") from None


def to_dict(cfg) -> dict:
    """Plain-data view of a config (enums as values, tuples as lists), e.g. for logging."""

    def conv(v):
        if dataclasses.is_dataclass(v):
            return {f.name: conv(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, enum.Enum):
            return v.value
        if isinstance(v, tuple | list):
            return [conv(x) for x in v]
        return v

    return conv(cfg)
