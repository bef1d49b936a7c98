"""Typed configs: dataclasses filled from recipe YAML (`pipelines/`) and `key=value` overrides.

A config is a (possibly nested) dataclass per recipe section. `load_sections(recipe, overrides,
{"train": TrainConfig, ...})` reads the YAML, applies dotted overrides (`train.lr=3e-4`,
`model.d_model=128`), and rejects unknown keys (naming the closest valid ones) and wrong types.
A recipe may start from another with `base: NAME` (a packaged recipe name or a YAML path, relative
to the recipe's folder) and list only what it changes; bases chain. The merge goes section by
section and key by key: a key's value (a list, a mapping such as `train.lr_multipliers`) replaces
the base's whole, so a recipe says exactly what it means.
`to_dict` gives the resolved form saved with every artifact.
"""

from __future__ import annotations

import dataclasses
import difflib
import types
import typing
from importlib import resources
from pathlib import Path
from typing import Any, TypeVar

import yaml

from .bounded import loads_yaml, read_text
from .errors import MocaError

C = TypeVar("C")

RECIPES_PACKAGE = "moca3d_cli.pipelines"


def recipe_path(name_or_path: str | Path) -> Path:
    """A recipe given as a path, or by name (`demo`, `omni3d_paper`) from the packaged `pipelines/`."""
    p = Path(name_or_path)
    if p.is_file():
        return p
    # not a file here (a folder that happens to share the name does not count): a packaged recipe,
    # so `--recipe demo` and `--recipe pipelines/demo.yaml` work from any directory
    stem = p.stem if p.suffix in (".yaml", ".yml") else p.name
    packaged = resources.files(RECIPES_PACKAGE) / f"{stem}.yaml"
    if packaged.is_file():
        return Path(str(packaged))
    known = sorted(f.name[:-5] for f in resources.files(RECIPES_PACKAGE).iterdir() if f.name.endswith(".yaml"))
    raise MocaError(f"{name_or_path}: recipe not found (a YAML path, or one of: {', '.join(known)})")


def read_yaml(path: Path) -> dict:
    try:
        data = loads_yaml(read_text(path, "recipe")) or {}
    except yaml.YAMLError as exc:
        raise MocaError(f"{path}: not valid YAML ({str(exc).splitlines()[0]})") from None
    if not isinstance(data, dict):
        raise MocaError(f"{path}: the recipe must be a mapping of keys to values")
    return data


BASE_KEY = "base"


def read_recipe(name_or_path: str | Path, _chain: tuple[Path, ...] = ()) -> tuple[dict, Path]:
    """A recipe's sections with its `base:` chain merged in (the recipe's own values win), and its path."""
    path = recipe_path(name_or_path)
    if path.resolve() in _chain:
        cycle = " -> ".join(str(p) for p in (*_chain, path.resolve()))
        raise MocaError(f"{_chain[0]}: 'base' chain is a cycle ({cycle})")
    data = read_yaml(path)
    for name, section in data.items():
        if name != BASE_KEY and section is not None and not isinstance(section, dict):
            raise MocaError(f"{path}: section '{name}' must be a mapping of keys to values, got {section!r}")
    base = data.pop(BASE_KEY, None)
    if base is None:
        return data, path
    if not isinstance(base, str) or not base:
        raise MocaError(f"{path}: 'base' must be a recipe name or YAML path, got {base!r}")
    # a relative base path means the recipe's own folder, so a recipe and its base move together
    beside = path.parent / base
    try:
        parent, _ = read_recipe(beside if beside.is_file() else base, (*_chain, path.resolve()))
    except MocaError as exc:
        if str(exc).startswith(f"{base}: recipe not found"):
            raise MocaError(f"{path}: 'base: {base}': {str(exc).removeprefix(f'{base}: ')}") from None
        raise
    merged = dict(parent)
    for name, section in data.items():
        merged[name] = {**(parent.get(name) or {}), **(section or {})}
    return merged, path


def unknown_name(what: str, key: str, valid: list[str], prefix: str = "") -> str:
    """`unknown key 'train.lrr' — did you mean 'train.lr'?`; the whole list only when nothing is close.
    Names are compared without their shared `prefix`, which would make every key look alike."""
    close = difflib.get_close_matches(key, valid, n=3, cutoff=0.6)
    if close:
        return f"unknown {what} '{prefix}{key}' — did you mean {' or '.join(repr(prefix + c) for c in close)}?"
    return f"unknown {what} '{prefix}{key}' (valid: {', '.join(prefix + v for v in valid)})"


def parse_value(raw: str) -> Any:
    """An override's value as YAML reads it (`3e-4`, `[a,b]`, `true`), or the text itself."""
    try:
        return loads_yaml(raw) if raw != "" else ""
    except yaml.YAMLError:
        return raw


def parse_overrides(pairs: list[str] | None) -> dict:
    """`["a.b=1", "c=x"]` -> nested dict with YAML-typed values."""
    out: dict = {}
    for pair in pairs or []:
        if "=" not in pair:
            raise MocaError(f"override '{pair}': expected key=value (e.g. train.lr=3e-4)")
        key, raw = pair.split("=", 1)
        value = parse_value(raw)
        node = out
        parts = key.strip().split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise MocaError(f"override '{pair}': '{part}' is set both as a value and as a section")
        node[parts[-1]] = value
    return out


def deep_merge(base: dict, update: dict) -> dict:
    out = dict(base)
    for k, v in update.items():
        out[k] = deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _coerce_scalar(value: Any, tp: Any, key: str, source: str) -> Any:
    if tp is float:
        if isinstance(value, str):  # YAML 1.1 reads `2e-4` (no dot) as a string
            try:
                value = float(value)
            except ValueError:
                pass
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise MocaError(f"{source}: '{key}' must be a number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not (isinstance(value, int) or (isinstance(value, float) and value.is_integer())):
            raise MocaError(f"{source}: '{key}' must be an integer, got {value!r}")
        return int(value)
    if tp is bool:
        if not isinstance(value, bool):
            raise MocaError(f"{source}: '{key}' must be true or false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, (str, int, float)) or isinstance(value, bool):
            raise MocaError(f"{source}: '{key}' must be a string, got {value!r}")
        return str(value)
    return value


def _coerce(value: Any, tp: Any, key: str, source: str) -> Any:
    origin = typing.get_origin(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, key, source)
            except MocaError as exc:
                errors.append(str(exc))
        raise MocaError(errors[0] if errors else f"{source}: '{key}' has the wrong type")
    if origin is typing.Literal:
        if value not in typing.get_args(tp):
            raise MocaError(f"{source}: '{key}' must be one of {list(typing.get_args(tp))}, got {value!r}")
        return value
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise MocaError(f"{source}: '{key}' must be a section (mapping), got {value!r}")
        return _build(tp, value, source, prefix=key + ".")
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise MocaError(f"{source}: '{key}' must be a list, got {value!r}")
        args = typing.get_args(tp)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(args) != len(value):
                raise MocaError(f"{source}: '{key}' must have {len(args)} items, got {len(value)}")
            return tuple(_coerce(v, a, key, source) for v, a in zip(value, args, strict=True))
        inner = args[0] if args else Any
        seq = [_coerce(v, inner, key, source) for v in value]
        return tuple(seq) if origin is tuple else seq
    if origin is dict:
        if not isinstance(value, dict):
            raise MocaError(f"{source}: '{key}' must be a mapping, got {value!r}")
        return dict(value)
    return _coerce_scalar(value, tp, key, source)


def _build(cls: type[C], data: dict, source: str, prefix: str = "") -> C:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = [k for k in data if k not in fields]
    if unknown:
        raise MocaError(f"{source}: " + unknown_name("key", unknown[0], list(fields), prefix))
    kwargs = {}
    for name, f in fields.items():
        if name in data:
            kwargs[name] = _coerce(data[name], hints[name], prefix + name, source)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise MocaError(f"{source}: missing key '{prefix}{name}' (the recipe must set it)")
    return cls(**kwargs)


def from_dict(cls: type[C], data: dict, source: str = "config") -> C:
    return _build(cls, data, source)


def to_dict(cfg: Any) -> Any:
    """The resolved config as plain data (tuples become lists) for YAML/JSON."""
    if dataclasses.is_dataclass(cfg):
        return {f.name: to_dict(getattr(cfg, f.name)) for f in dataclasses.fields(cfg)}
    if isinstance(cfg, (list, tuple)):
        return [to_dict(v) for v in cfg]
    if isinstance(cfg, dict):
        return {k: to_dict(v) for k, v in cfg.items()}
    if isinstance(cfg, Path):
        return str(cfg)
    return cfg


def dump_yaml(cfg: Any) -> str:
    return yaml.safe_dump(to_dict(cfg), sort_keys=False)


def _nested(values: dict[str, Any]) -> dict:
    """`{"a.b": 1}` -> `{"a": {"b": 1}}` (values already typed, as a command's flags give them)."""
    out: dict = {}
    for key, value in values.items():
        section, _, name = key.partition(".")
        out.setdefault(section, {})[name] = value
    return out


def _check_override_sections(over: dict, sections: dict[str, type], keys: dict[str, type]) -> None:
    read = list(sections) + list(keys)
    for key, value in over.items():
        if key not in sections and not any(k.startswith(key + ".") for k in keys):
            raise MocaError(f"override '{key}': " + unknown_name("section", key, list(sections) or read)
                            + f" (this command reads {', '.join(read)}, e.g. {read[0]}.KEY=VALUE)")
        if not isinstance(value, dict):
            raise MocaError(f"override '{key}={value}': '{key}' is a section; set its keys as {key}.KEY=VALUE")
        if key not in sections:
            extra = [k for k in value if f"{key}.{k}" not in keys]
            if extra:
                raise MocaError(f"override '{key}.{extra[0]}': this command reads only "
                                f"{', '.join(k for k in keys if k.startswith(key + '.'))} of section '{key}'")


def load_sections(recipe: str | Path | None, overrides: list[str] | None, sections: dict[str, type], *,
                  keys: dict[str, type] | None = None, values: dict[str, Any] | None = None) -> dict:
    """Several sections of one recipe, e.g. {"model": MoCA3DConfig, "train": TrainConfig}, each checked
    against its ranges (ranges.py); `keys` adds single keys of other sections ({"model.input_size": int},
    returned under their dotted name). `values` are typed settings (a command's flags, by dotted key)
    under the overrides.

    Overrides use full dotted paths (`train.lr=3e-4`); a path into a section this stage does not
    read is an error that names the sections it does read.
    """
    from .ranges import check_ranges, check_value

    keys = keys or {}
    data: dict = {}
    source = "config"
    if recipe is not None:
        data, path = read_recipe(recipe)
        source = str(path)
    over = parse_overrides(overrides)
    _check_override_sections(over, sections, keys)
    if over or values:
        source = f"{source} + overrides"
    over = deep_merge(_nested(values or {}), over)
    out = {}
    for name, cls in sections.items():
        out[name] = _build(cls, deep_merge(data.get(name) or {}, over.get(name, {})), source, prefix=name + ".")
        check_ranges(out[name], name, source)
    for dotted, tp in keys.items():
        section, _, name = dotted.partition(".")
        merged = deep_merge(data.get(section) or {}, over.get(section, {}))
        if name not in merged:
            raise MocaError(f"{source}: missing key '{dotted}' (the recipe must set it)")
        out[dotted] = _coerce(merged[name], tp, dotted, source)
        check_value(section, name, out[dotted], source)
    return out
