"""Config files and `--config.key=value` overrides for every gphys-jax command line.

A config is a Python file defining `get_config() -> ml_collections.ConfigDict` (big_vision / flax
style), optionally `validate(config)` raising `ValueError` for bad values. `parse_args` reads
`--config PATH` plus overrides `--config.a.b=VALUE` and any extra `--name VALUE` flags the caller
declares. Bad input (unknown key, wrong type) raises `ConfigError` with a one-line cause; the CLIs
print it and exit 2, so a user never sees a traceback for a typo.
"""

from __future__ import annotations

import ast
import difflib
import importlib.util
import os
import sys
from typing import Any, Sequence

import ml_collections


class ConfigError(ValueError):
    """A one-line, user-facing configuration error."""


def _flat_keys(cfg: ml_collections.ConfigDict, prefix: str = "") -> list[str]:
    keys = []
    for k, v in cfg.items():
        name = f"{prefix}{k}"
        keys.append(name)
        if isinstance(v, ml_collections.ConfigDict):
            keys.extend(_flat_keys(v, name + "."))
    return keys


def load_config_file(path: str):
    """Import `path`; return `(get_config(), validate or None)`."""
    if not os.path.isfile(path):
        raise ConfigError(f"config file not found: {path}")
    name = "_gphys_cfg_" + os.path.splitext(os.path.basename(path))[0]
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    if not hasattr(mod, "get_config"):
        raise ConfigError(f"{path} defines no get_config()")
    return mod.get_config(), getattr(mod, "validate", None)


def _coerce(key: str, old: Any, text: str) -> Any:
    if isinstance(old, bool):
        low = text.lower()
        if low in ("1", "true", "yes", "on"):
            return True
        if low in ("0", "false", "no", "off"):
            return False
        raise ConfigError(f"--config.{key}: expected a boolean, got {text!r}")
    if isinstance(old, int):
        try:
            return int(text)
        except ValueError:
            raise ConfigError(f"--config.{key}: expected an integer, got {text!r}") from None
    if isinstance(old, float):
        try:
            return float(text)
        except ValueError:
            raise ConfigError(f"--config.{key}: expected a number, got {text!r}") from None
    if isinstance(old, str) or old is None:
        return text
    if isinstance(old, (tuple, list)):
        try:
            val = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            val = tuple(t.strip() for t in text.strip("()[] ").split(",") if t.strip())
        if not isinstance(val, (tuple, list)):
            val = (val,)
        if old:  # keep the element type of the default (ints stay ints, floats floats)
            kinds = {type(x) for x in old}
            if len(kinds) == 1:
                kind = kinds.pop()
                if kind in (int, float, bool, str):
                    val = tuple(_coerce(key, kind(), str(x)) if not isinstance(x, kind) or
                                (kind is int and isinstance(x, bool)) else x for x in val)
        return type(old)(val)
    raise ConfigError(f"--config.{key}: cannot override a value of type {type(old).__name__}")


def apply_override(cfg: ml_collections.ConfigDict, key: str, text: str) -> None:
    """Set `cfg.<key>` (dotted) from its command-line text, keeping the existing type."""
    parts = key.split(".")
    node = cfg
    for i, p in enumerate(parts):
        if not isinstance(node, ml_collections.ConfigDict) or p not in node:
            known = _flat_keys(cfg)
            close = difflib.get_close_matches(key, known, n=3, cutoff=0.5)
            hint = f"; did you mean {', '.join(close)}?" if close else ""
            raise ConfigError(f"unknown config key {key!r}{hint}")
        if i < len(parts) - 1:
            node = node[p]
    old = node[parts[-1]]
    if isinstance(old, ml_collections.ConfigDict):
        raise ConfigError(f"--config.{key} is a group; set one of its fields")
    with node.unlocked() if hasattr(node, "unlocked") else _null():
        node[parts[-1]] = _coerce(key, old, text)


class _null:
    def __enter__(self):
        return self

    def __exit__(self, *a):
        return False


def parse_args(argv: Sequence[str], extra: dict[str, Any] | None = None,
               default_config: str | None = None):
    """Parse `--config PATH --config.k=v ... --flag VALUE` from `argv`.

    Args:
      argv: the arguments (without the program name).
      extra: allowed extra flags and their defaults, e.g. `{"out": None, "checkpoint": None}`.
      default_config: used when `--config` is absent.
    Returns:
      (config, extras dict). Raises ConfigError on bad input.
    """
    extra = dict(extra or {})
    path = default_config
    overrides: list[tuple[str, str]] = []
    args = list(argv)
    i = 0
    while i < len(args):
        a = args[i]
        if not a.startswith("--"):
            raise ConfigError(f"unexpected argument {a!r}")
        body = a[2:]
        if "=" in body:
            name, val = body.split("=", 1)
        else:
            name = body
            if name.startswith("config.") or name in ("config",) or (name in extra and not isinstance(extra[name], bool)):
                if i + 1 >= len(args):
                    raise ConfigError(f"--{name} needs a value")
                val = args[i + 1]
                i += 1
            else:
                val = "true"
        if name == "config":
            path = val
        elif name.startswith("config."):
            overrides.append((name[len("config."):], val))
        elif name in extra:
            default = extra[name]
            extra[name] = _coerce(name, default, val) if default is not None else val
        else:
            close = difflib.get_close_matches(name, ["config", *extra], n=3, cutoff=0.5)
            hint = f"; did you mean --{', --'.join(close)}?" if close else ""
            raise ConfigError(f"unknown flag --{name}{hint}")
        i += 1
    if path is None:
        raise ConfigError("missing --config PATH")
    cfg, validate = load_config_file(path)
    for k, v in overrides:
        apply_override(cfg, k, v)
    if validate is not None:
        validate(cfg)
    return cfg, extra


def dataclass_group(cls, exclude: Sequence[str] = (), **extra) -> ml_collections.ConfigDict:
    """A config group holding every field of dataclass `cls` at its default, plus `extra` keys.

    The default lives once, in the dataclass beside the code that uses it; a config file then sets only
    what differs (big_vision style), and `--config.GROUP.FIELD=VALUE` works for every field. `exclude`
    names fields the command fills in from elsewhere (e.g. the model's grid from `config.data`).
    """
    import dataclasses
    g = ml_collections.ConfigDict()
    for f in dataclasses.fields(cls):
        if f.name in exclude:
            continue
        if f.default is not dataclasses.MISSING:
            g[f.name] = f.default
        elif f.default_factory is not dataclasses.MISSING:
            g[f.name] = f.default_factory()
    for k, v in extra.items():
        g[k] = v
    return g


def build_dataclass(cls, group, name: str, extra: Sequence[str] = (), **fixed):
    """`cls(**group, **fixed)`, leaving out the group's `extra` keys (the command's own settings).

    This is where a config group is validated: a key that is neither a field nor in `extra` is a
    ConfigError naming close matches, and the dataclass's own checks (ValueError, TypeError in
    `__post_init__`) become a one-line ConfigError `config.NAME: ...`. Lists become tuples (JSON).
    Fields the group lacks (a config.json saved before they existed) keep their defaults.
    """
    import dataclasses
    fields = {f.name for f in dataclasses.fields(cls)}
    kw = {}
    for k, v in (group or {}).items():
        if k in extra:
            continue
        if k in fixed:
            raise ConfigError(f"'{name}.{k}' is not a config key: the command derives it from other keys")
        if k not in fields:
            close = difflib.get_close_matches(k, sorted((fields | set(extra)) - (set(fixed) - set(extra))), n=3, cutoff=0.5)
            hint = f"; did you mean {', '.join(name + '.' + c for c in close)}?" if close else ""
            raise ConfigError(f"unknown config key '{name}.{k}'{hint}")
        kw[k] = tuple(v) if isinstance(v, list) else v
    try:
        return cls(**kw, **fixed)
    except (TypeError, ValueError) as e:
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        for sep in (".", ": "):   # 'PlannerConfig.mask_thresh must ...' -> 'config.planner.mask_thresh must ...'
            if msg.startswith(cls.__name__ + sep):
                raise ConfigError(f"config.{name}{sep}{msg[len(cls.__name__) + len(sep):]}") from None
        raise ConfigError(f"config.{name}: {msg}") from None


def check_range(name: str, value, lo=None, hi=None) -> None:
    """Raise ConfigError unless lo <= value <= hi (bounds optional)."""
    if isinstance(value, float) and value != value:
        raise ConfigError(f"config.{name} is NaN")
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        rng = f"[{lo if lo is not None else '-inf'}, {hi if hi is not None else 'inf'}]"
        raise ConfigError(f"config.{name} = {value!r} is out of range {rng}")


HELP_FOOTER = ("Config fields: --config FILE.py, then --config.key=value for any field (a typo gets a one-line "
               "error naming close matches).")


def run_main(main, argv=None) -> None:
    """Run `main(argv)`, turning ConfigError (and ValueError tagged user-facing) into one line.

    `-h` / `--help` anywhere in argv prints the docstring of `main`'s module (the CLI's usage) and exits 0.
    """
    argv = sys.argv[1:] if argv is None else argv
    if any(a in ("-h", "--help") for a in argv):
        mod = sys.modules.get(getattr(main, "__module__", ""), None)
        doc = (getattr(mod, "__doc__", None) or getattr(main, "__doc__", None) or "").strip()
        print(doc or "no usage text", end="\n\n")
        if "--config" in doc:
            print(HELP_FOOTER)
        sys.exit(0)
    try:
        main(argv)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
