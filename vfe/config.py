"""Config files and ``section.key=value`` overrides: one parser, one set of rules for every CLI.

* :func:`parse_value` / :func:`load_yaml` read YAML with the **YAML 1.2 core schema** for plain
  scalars (:class:`Yaml12Loader`): ``2e-3``, ``5e-4``, ``1e5``, ``1E-3`` and ``.5`` are floats, ``010``
  is the integer 10, ``true``/``false`` (any case form of the spec) are the only booleans, and
  ``null``/``~``/empty is None. PyYAML's ``safe_load`` follows YAML 1.1, which reads ``2e-3`` as the
  *string* ``'2e-3'`` (its float pattern needs a dot and a signed exponent), ``010`` as 8, ``1:30`` as
  90 and ``yes``/``off`` as booleans; a learning rate given as ``2e-3`` then fails deep inside
  training.
* :func:`apply_overrides` merges ``a.b=value`` items into a config dict; :func:`merge` does the same
  for a mapping (a config file). Both check every key against a *schema* (see below) and refuse an
  unknown one with :class:`ConfigError`, naming the key and listing the valid ones.
* :class:`Key` describes one value (type, range, choices, default); :func:`check_values` checks a
  config against a table of them and returns it normalised (``2`` -> ``2.0`` for a float key, a
  path object -> ``str``).
* :func:`check_kwargs` checks keyword arguments against a callable's signature (e.g. a ``ppo``
  section against ``stable_baselines3.PPO``, passed in by the caller: this module imports no
  third-party library besides PyYAML).

A *schema* maps a section name to one of

* a ``dict`` of :class:`Key` (or nested schemas): the section's keys are exactly these;
* a callable (a class, a dataclass, a function): the keys are its keyword parameters
  (:func:`signature_keys`; :func:`signature_schema` makes a table of them that can leave some out,
  such as SB3's ``policy`` and ``env``); values below the first level are left to the callable;
* ``None``: any key is accepted.

Why not OmegaConf: it is not a dependency of this project, and what is needed here is small (YAML 1.2
numbers, known keys, typed ranges); OmegaConf's structured configs would also not check the
signature of a third-party class such as SB3's ``PPO``, and its interpolation syntax (``${...}``) is a
feature none of these configs wants. Every error here is a :class:`ConfigError` (a ``ValueError``)
with a one-line message, which CLIs print in argparse style.
"""

from __future__ import annotations

import copy
import dataclasses
import inspect
import math
import os
import re
import types
import typing
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import yaml

__all__ = ["ConfigError", "Key", "Yaml12Loader", "apply_overrides", "check_kwargs", "check_values",
           "dataclass_keys", "defaults_of", "load_config_file", "load_yaml", "merge", "parse_override",
           "parse_value", "signature_keys", "signature_schema"]


class ConfigError(ValueError):
    """A config file, override or value is malformed, unknown or out of range (one-line message)."""


# -- YAML 1.2 core schema -----------------------------------------------------------------------------
class Yaml12Loader(yaml.SafeLoader):
    """``yaml.SafeLoader`` with the YAML 1.2 core schema's resolvers for bool, int, float and null.

    Only the implicit resolution of *plain* scalars changes; quoted scalars stay strings and explicit
    tags (``!!str``, ``!!float``) behave as in PyYAML.
    """


_CORE_TAGS = ("tag:yaml.org,2002:bool", "tag:yaml.org,2002:int", "tag:yaml.org,2002:float",
              "tag:yaml.org,2002:null")
Yaml12Loader.yaml_implicit_resolvers = {
    first: [(tag, rx) for tag, rx in resolvers if tag not in _CORE_TAGS]
    for first, resolvers in yaml.SafeLoader.yaml_implicit_resolvers.items()
}
_RESOLVERS = {
    "tag:yaml.org,2002:bool": (r"^(?:true|True|TRUE|false|False|FALSE)$", "tTfF"),
    "tag:yaml.org,2002:int": (r"^(?:[-+]?[0-9]+|0o[0-7]+|0x[0-9a-fA-F]+)$", "-+0123456789"),
    "tag:yaml.org,2002:float": (r"^(?:[-+]?(?:\.[0-9]+|[0-9]+(?:\.[0-9]*)?)(?:[eE][-+]?[0-9]+)?"
                                r"|[-+]?\.(?:inf|Inf|INF)|\.(?:nan|NaN|NAN))$", "-+0123456789."),
    "tag:yaml.org,2002:null": (r"^(?:~|null|Null|NULL|)$", ["~", "n", "N", ""]),
}
for _tag, (_rx, _first) in _RESOLVERS.items():
    Yaml12Loader.add_implicit_resolver(_tag, re.compile(_rx), list(_first))


def _construct_int(loader: yaml.SafeLoader, node: yaml.Node) -> int:
    text = loader.construct_scalar(node)
    if text.startswith("0o"):
        return int(text[2:], 8)
    if text.startswith("0x"):
        return int(text[2:], 16)
    return int(text, 10)  # "010" is 10 (YAML 1.1: 8)


def _construct_float(loader: yaml.SafeLoader, node: yaml.Node) -> float:
    text = loader.construct_scalar(node).lower()
    if text.lstrip("+-") == ".inf":
        return -math.inf if text.startswith("-") else math.inf
    if text == ".nan":
        return math.nan
    return float(text)


def _construct_bool(loader: yaml.SafeLoader, node: yaml.Node) -> bool:
    return loader.construct_scalar(node).lower() == "true"


Yaml12Loader.add_constructor("tag:yaml.org,2002:int", _construct_int)
Yaml12Loader.add_constructor("tag:yaml.org,2002:float", _construct_float)
Yaml12Loader.add_constructor("tag:yaml.org,2002:bool", _construct_bool)


def parse_value(text: str) -> Any:
    """One override value, read as YAML 1.2 (``2e-3`` -> 0.002, ``[1, 2]`` -> list, ``null`` -> None,
    ``{a: 1}`` -> dict, ``abc`` -> ``'abc'``); an empty text is None. Invalid YAML (an unclosed ``[``)
    is a :class:`ConfigError`."""
    if text.strip() == "":
        return None
    try:
        return yaml.load(text, Loader=Yaml12Loader)  # noqa: S506 (a SafeLoader subclass)
    except yaml.YAMLError as err:
        raise ConfigError(f"cannot parse {text!r} as a YAML value ({_one_line(err)})") from err


def load_yaml(path: str | os.PathLike, mapping: bool = True) -> Any:
    """A YAML file read with :class:`Yaml12Loader` (``lr: 2e-3`` is a float). A missing file is a
    ``FileNotFoundError``, invalid YAML or (with ``mapping``) a top level other than a mapping a
    :class:`ConfigError`, each naming the file. An empty file is ``{}`` (with ``mapping``)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"config file {path} does not exist")
    try:
        with open(path, encoding="utf-8") as fh:
            data = yaml.load(fh, Loader=Yaml12Loader)  # noqa: S506
    except (yaml.YAMLError, UnicodeDecodeError) as err:
        raise ConfigError(f"config file {path} is not valid YAML ({_one_line(err)})") from err
    if mapping:
        if data is None:
            return {}
        if not isinstance(data, dict):
            raise ConfigError(f"config file {path} must hold a mapping of sections, got {type(data).__name__}")
    return data


def _one_line(err: BaseException) -> str:
    return " ".join(str(err).split())


# -- typed keys ----------------------------------------------------------------------------------------
_TYPE_NAMES = {bool: "a boolean (true/false)", int: "an integer", float: "a number", str: "a string",
               list: "a list", dict: "a mapping"}


@dataclasses.dataclass(frozen=True)
class Key:
    """One config value: its ``default``, ``type`` and allowed range.

    ``type`` is ``bool``, ``int`` (an integral float such as ``1e3`` is accepted and made an int;
    ``1.7`` is refused), ``float`` (an int is made a float; NaN and inf are refused unless
    ``finite=False``), ``str`` (a path object is made a ``str``), ``list`` or ``dict``. ``lo``/``hi``
    bound a number (exclusive with ``lo_open``/``hi_open``); ``choices`` restricts a string;
    ``also`` lists literal values accepted besides the type (e.g. ``"auto"`` for a bool switch);
    ``optional`` lets the value be None (the default when ``default`` is None). For a list, ``length``
    fixes its length and ``item`` checks every element. ``help`` says what the key does.
    """

    default: Any
    type: type
    help: str = ""
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    choices: tuple = ()
    also: tuple = ()
    optional: bool | None = None
    finite: bool = True
    length: int | None = None
    item: Key | None = None

    @property
    def nullable(self) -> bool:
        return self.default is None if self.optional is None else self.optional

    def expected(self) -> str:
        """What the key takes, in words (for error messages): ``an integer >= 1``."""
        if self.choices:
            what = " or ".join(repr(c) for c in self.choices)
        else:
            what = _TYPE_NAMES.get(self.type, self.type.__name__)
            lo, hi = self.lo, self.hi
            if self.type in (int, float) and lo is not None and hi is not None:
                what += f" in {'(' if self.lo_open else '['}{lo:g}, {hi:g}{')' if self.hi_open else ']'}"
            elif self.type in (int, float) and lo is not None:
                what += f" {'>' if self.lo_open else '>='} {lo:g}"
            elif self.type in (int, float) and hi is not None:
                what += f" {'<' if self.hi_open else '<='} {hi:g}"
            if self.type is list and self.length is not None:
                what += f" of {self.length}"
            if self.type is list and self.item is not None:
                what += f" ({self.item.expected()} each)"
        extra = [repr(a) for a in self.also] + (["null"] if self.nullable else [])
        return what + "".join(f" or {e}" for e in extra)

    def check(self, name: str, value: Any) -> Any:
        """``value`` normalised, or :class:`ConfigError` naming ``name`` and what is expected."""
        if value is None and self.nullable:
            return None
        if any(value == a and type(value) is type(a) for a in self.also):
            return value
        v = self._coerce(value)
        if v is _BAD:
            raise ConfigError(f"{name} must be {self.expected()}, got {value!r}")
        if self.choices and v not in self.choices:
            raise ConfigError(f"{name} must be {self.expected()}, got {value!r}")
        if self.type in (int, float):
            if self.type is float and self.finite and not math.isfinite(v):
                raise ConfigError(f"{name} must be a finite number, got {value!r}")
            below = self.lo is not None and (v <= self.lo if self.lo_open else v < self.lo)
            above = self.hi is not None and (v >= self.hi if self.hi_open else v > self.hi)
            if below or above:
                raise ConfigError(f"{name} must be {self.expected()}, got {value!r}")
        if self.type is list:
            if self.length is not None and len(v) != self.length:
                raise ConfigError(f"{name} must be {self.expected()}, got {len(v)} items: {value!r}")
            if self.item is not None:
                v = [self.item.check(f"{name}[{i}]", x) for i, x in enumerate(v)]
        return v

    def _coerce(self, value: Any) -> Any:
        t = self.type
        if t is object:  # any value (signature_schema)
            return value
        if t is bool:
            return value if isinstance(value, bool) else _BAD
        if isinstance(value, bool):  # True is an int to Python, not to a config
            return _BAD
        if t is int:
            if isinstance(value, int):
                return value
            if isinstance(value, float) and math.isfinite(value) and value.is_integer():
                return int(value)
            return _BAD
        if t is float:
            return float(value) if isinstance(value, (int, float)) else _BAD
        if t is str:
            if isinstance(value, os.PathLike):
                return os.fspath(value)
            return value if isinstance(value, str) else _BAD
        if t is list:
            return list(value) if isinstance(value, (list, tuple)) else _BAD
        return value if isinstance(value, t) else _BAD


_BAD = object()


def defaults_of(table: Mapping[str, Key]) -> dict:
    """``{key: default}`` of a table of :class:`Key` (nested tables give nested dicts)."""
    return {k: defaults_of(v) if isinstance(v, Mapping) else copy.deepcopy(v.default) for k, v in table.items()}


def check_values(cfg: Mapping, schema: Mapping, where: str = "") -> dict:
    """A copy of ``cfg`` with every :class:`Key` of ``schema`` checked and normalised
    (:meth:`Key.check`); a missing key gets its default, an unknown one is refused. Sections whose
    schema is a dataclass have the values they hold checked against the field types
    (:func:`dataclass_keys`; ranges are left to the dataclass); other callables and None sections
    are copied unchecked. The first bad
    value raises :class:`ConfigError` naming it (``train.lr must be a number >= 0, got 'abc'``)."""
    _refuse_unknown(cfg, schema, where)
    out = copy.deepcopy(dict(cfg))
    for name, spec in schema.items():
        full = f"{where}{name}"
        if isinstance(spec, Key):
            out[name] = spec.check(full, out.get(name, copy.deepcopy(spec.default)))
        elif dataclasses.is_dataclass(spec) and isinstance(spec, type) and isinstance(out.get(name), Mapping):
            sub, keys = dict(out[name]), dataclass_keys(spec)
            _refuse_unknown(sub, spec, f"{full}.")
            out[name] = {k: keys[k].check(f"{full}.{k}", v) if k in keys else v for k, v in sub.items()}
        elif isinstance(spec, Mapping):
            sub = out.get(name)
            sub = {} if sub is None else sub
            if not isinstance(sub, Mapping):
                raise ConfigError(f"{full} is a section: it must be a mapping, got {sub!r}")
            out[name] = check_values(sub, spec, f"{full}.")
    return out


def dataclass_keys(cls: type) -> dict[str, Key]:
    """:class:`Key` entries (type only, no range) for the fields of a dataclass whose annotation is
    ``bool``, ``int``, ``float``, ``str``, ``dict``, ``tuple[T, ...]``/``list[T]`` of those, or one
    of them ``| None``; other fields are left out (the dataclass checks them itself)."""
    hints = typing.get_type_hints(cls)
    out: dict[str, Key] = {}
    for f in dataclasses.fields(cls):
        key = _key_for_hint(hints.get(f.name))
        if key is not None:
            out[f.name] = key
    return out


def _key_for_hint(hint: Any) -> Key | None:
    optional = False
    args = typing.get_args(hint)
    if typing.get_origin(hint) in (typing.Union, types.UnionType) and type(None) in args:
        rest = [a for a in args if a is not type(None)]
        if len(rest) != 1:
            return None
        hint, optional = rest[0], True
    if hint in (bool, int, float, str, dict):
        return Key(None, hint, optional=optional)
    if typing.get_origin(hint) in (tuple, list):
        item = typing.get_args(hint)[:1]
        sub = _key_for_hint(item[0]) if item else None
        if sub is not None or not item:
            return Key(None, list, optional=optional, item=sub)
    return None


# -- keys against a schema -----------------------------------------------------------------------------
def signature_keys(fn: Callable, exclude: Iterable[str] = ()) -> frozenset[str] | None:
    """The keyword parameters of ``fn`` (for a class: of its constructor) minus ``exclude``; None
    when ``fn`` takes ``**kwargs`` (any key is then accepted)."""
    params = inspect.signature(fn).parameters.values()
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params):
        return None
    ok = (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)
    return frozenset(p.name for p in params if p.kind in ok and p.name != "self") - set(exclude)


def signature_schema(fn: Callable, exclude: Iterable[str] = ()) -> dict[str, Key]:
    """A section schema of ``fn``'s keyword parameters minus ``exclude`` (any value each, default
    the parameter's): ``{"ppo": signature_schema(PPO, exclude=("policy", "env"))}`` refuses
    ``ppo.env=...`` and ``ppo.not_an_arg=1`` and accepts every other PPO argument. ``fn`` must not
    take ``**kwargs``."""
    keys = signature_keys(fn, exclude)
    if keys is None:
        raise TypeError(f"{_qualname(fn)} takes **kwargs: its signature does not say which keys are valid")
    params = inspect.signature(fn).parameters
    return {k: Key(None if params[k].default is inspect.Parameter.empty else params[k].default, object,
                   optional=True) for k in sorted(keys)}


def check_kwargs(name: str, kwargs: Mapping[str, Any], fn: Callable, exclude: Iterable[str] = ()) -> None:
    """Refuse (:class:`ConfigError`) keys of ``kwargs`` that ``fn`` does not take, naming them and
    listing the valid ones: ``check_kwargs("ppo", cfg["ppo"], PPO, exclude=("policy", "env"))``."""
    valid = signature_keys(fn, exclude)
    if valid is None:
        return
    unknown = sorted(set(kwargs) - valid)
    if unknown:
        keys = ", ".join(f"{name}.{k}" for k in unknown)
        raise ConfigError(f"unknown config key {keys} (not an argument of {_qualname(fn)}); "
                          + (f"valid keys: {', '.join(sorted(valid))}" if valid else "it takes none"))


def _qualname(fn: Callable) -> str:
    return f"{getattr(fn, '__module__', '?')}.{getattr(fn, '__qualname__', repr(fn))}"


def _valid_keys(spec: Any) -> frozenset[str] | None:
    if spec is None:
        return None
    if isinstance(spec, Mapping):
        return frozenset(spec)
    if not callable(spec):
        return None
    if dataclasses.is_dataclass(spec) and isinstance(spec, type):
        return frozenset(f.name for f in dataclasses.fields(spec) if f.init)
    return signature_keys(spec)


def _refuse_unknown(values: Mapping, spec: Any, where: str) -> None:
    valid = _valid_keys(spec)
    if valid is None:
        return
    unknown = sorted(set(values) - valid)
    if unknown:
        keys = ", ".join(f"{where}{k}" for k in unknown)
        if where:
            raise ConfigError(f"unknown config key {keys}; valid keys in {where.rstrip('.')}: "
                              f"{', '.join(sorted(valid))}")
        raise ConfigError(f"unknown config section {keys}; valid sections: {', '.join(sorted(valid))}")


def merge(cfg: Mapping, update: Mapping, schema: Mapping | None = None, where: str = "") -> dict:
    """``cfg`` updated by ``update`` (a copy): a mapping merges into a mapping key by key, anything
    else replaces. With ``schema`` (see the module docstring) an unknown section or key is a
    :class:`ConfigError` naming it (``where`` prefixes it, e.g. the file name)."""
    return _merge(cfg, update, schema, "", where)


def _is_section(spec: Any) -> bool:
    return isinstance(spec, Mapping) or (callable(spec) and not isinstance(spec, Key))


def _merge(cfg: Mapping, update: Any, spec: Any, path: str, where: str) -> dict:
    if not isinstance(update, Mapping):
        raise ConfigError(f"{where}{path.rstrip('.') or 'config'} must be a mapping, got {update!r}")
    try:
        _refuse_unknown(update, spec, path)
    except ConfigError as err:
        raise ConfigError(f"{where}{err}") from None
    out = copy.deepcopy(dict(cfg))
    for k, v in update.items():
        sub = spec.get(k) if isinstance(spec, Mapping) else None
        old = out.get(k)
        if _is_section(sub):  # a known section: merged key by key; an empty one (YAML `model:`) is kept
            if v is None:
                continue
            if not isinstance(v, Mapping):
                raise ConfigError(f"{where}{path}{k} is a section: give it as a mapping, got {v!r}")
            out[k] = _merge(old if isinstance(old, Mapping) else {}, v, sub, f"{path}{k}.", where)
        elif isinstance(sub, Key) and sub.type is not dict and isinstance(v, Mapping):
            raise ConfigError(f"{where}{path}{k} is a value ({sub.expected()}), not a section, got {v!r}")
        elif isinstance(v, Mapping) and isinstance(old, Mapping) and old:  # a mapping value: merged
            out[k] = _merge(old, v, None, f"{path}{k}.", where)
        else:
            out[k] = copy.deepcopy(v)
    return out


def parse_override(item: str) -> tuple[list[str], Any]:
    """``"a.b=value"`` -> (``["a", "b"]``, parsed value); no ``=`` or an empty key part is a
    :class:`ConfigError` naming the item."""
    key, eq, text = item.partition("=")
    parts = key.strip().split(".")
    if not eq or not all(p.strip() for p in parts):
        raise ConfigError(f"override {item!r} must look like section.key=value")
    try:
        value = parse_value(text)
    except ConfigError as err:
        raise ConfigError(f"override {item!r}: {err}") from None
    return [p.strip() for p in parts], value


def apply_overrides(cfg: Mapping, overrides: Iterable[str], schema: Mapping | None = None) -> dict:
    """``cfg`` (a copy) with ``a.b=value`` items applied in order (:func:`parse_override`,
    :func:`merge`). Without ``schema`` the valid keys are those already in ``cfg``; with it, those of
    the schema. Values of :class:`Key` entries are checked here too, so a bad one is named with its
    override (``override 'train.lr=abc': train.lr must be a number >= 0, got 'abc'``)."""
    out = copy.deepcopy(dict(cfg))
    spec = schema if schema is not None else _schema_from(out)
    for item in overrides:
        parts, value = parse_override(item)
        nested: Any = value
        for p in reversed(parts):
            nested = {p: nested}
        try:
            out = merge(out, nested, spec)
            key = _key_at(spec, parts)
            if key is not None:
                leaf = out
                for p in parts[:-1]:
                    leaf = leaf[p]
                leaf[parts[-1]] = key.check(".".join(parts), leaf[parts[-1]])
        except ConfigError as err:
            raise ConfigError(f"override {item!r}: {err}") from None
    return out


def _key_at(spec: Any, parts: list[str]) -> Key | None:
    for p in parts:
        if not isinstance(spec, Mapping):
            return None
        spec = spec.get(p)
    return spec if isinstance(spec, Key) else None


_LEAF = "leaf"  # a value of any type in an implicit schema (neither a section nor a Key)


def _schema_from(cfg: Mapping) -> dict:
    """The implicit schema of a config given without one: its own keys; a non-empty mapping is a
    section of the keys it holds, an empty one an open section, anything else a leaf."""
    return {k: (_schema_from(v) if v else None) if isinstance(v, Mapping) else _LEAF for k, v in cfg.items()}


def load_config_file(path: str | os.PathLike, overrides: Iterable[str] = (), schema: Mapping | None = None,
                     sections: Iterable[str] = (), what: str = "config") -> dict:
    """A config file (:func:`load_yaml`) merged against ``schema``, then ``overrides`` applied
    (:func:`apply_overrides`); each name in ``sections`` must be a mapping in the result. ``what``
    names the file's kind in the errors ("PPO config"). A missing file is a FileNotFoundError."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} {path} does not exist")
    cfg = merge({}, load_yaml(path), schema, where=f"{path}: ")
    cfg = apply_overrides(cfg, overrides, schema)
    for section in sections:
        if not isinstance(cfg.get(section), Mapping):
            raise ConfigError(f"{path}: section {section!r} missing or not a mapping")
    return cfg
