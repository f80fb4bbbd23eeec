"""``--set section.field=value``, and configs back from their records (checkpoints, exported policies)."""

from __future__ import annotations

from dataclasses import fields, is_dataclass, replace

from nonprehensile.config.checks import ConfigError


def parse_overrides(
    items: list[str] | tuple[str, ...], sections: tuple[str, ...] | None = None, why: str = ""
) -> dict[str, list[tuple[str, str]]]:
    """``section.field=value`` strings (e.g. ``ppo.init_std=0.3``, ``env.reward.potential_scale=5``) by section, in
    order; ConfigError for one without a section, a field or a value, or (``sections`` given) with a section not
    in ``sections`` (``why``: a reason appended to that message)."""
    out: dict[str, list[tuple[str, str]]] = {}
    for item in items:
        key, sep, value = item.partition("=")
        section, dot, path = key.strip().partition(".")
        if not sep or not dot or not path or not value.strip():
            raise ConfigError(f"--set {item!r}: use section.field=value, e.g. ppo.init_std=0.3")
        out.setdefault(section, []).append((path, value.strip()))
    unknown = sorted(set(out) - set(sections or out))
    if unknown:
        names = f"only {sections[0]}" if len(sections) == 1 else ", ".join(sections[:-1]) + f" or {sections[-1]}"
        raise ConfigError(f"--set {unknown[0]}.…: unknown section; use {names}{why}")
    return out


def _coerce(name: str, text: str, current):
    """``text`` as a value of the type of ``current`` (bool, int, float, str, or a tuple of those; a field that is
    None, such as ``ppo.critic_learning_rate``, takes a number or ``none``)."""
    try:
        if current is None:
            return None if text.lower() == "none" else float(text)
        if isinstance(current, bool):
            if text.lower() not in ("true", "false", "1", "0"):
                raise ValueError
            return text.lower() in ("true", "1")
        if isinstance(current, int):
            return int(text)
        if isinstance(current, float):
            return float(text)
        if isinstance(current, str):
            return text
        if isinstance(current, tuple):
            parts = [p.strip() for p in text.strip("()[] ").split(",") if p.strip()]
            kind = type(current[0]) if current else float
            return tuple(kind(p) for p in parts)
    except ValueError:
        pass
    raise ConfigError(f"--set {name}={text}: not a valid {type(current).__name__} (now {current!r})")


def apply_overrides(cfg, section: str, overrides: list[tuple[str, str]]):
    """``cfg`` (a config dataclass) with each ``(field path, value text)`` replaced, nested dataclasses by dotted
    paths, then validated; ConfigError naming ``section.path`` for an unknown field or a bad value."""
    for path, text in overrides:
        cfg = _replace_path(cfg, section, path.split("."), text)
    cfg.validate()
    return cfg


def _replace_path(cfg, prefix: str, parts: list[str], text: str):
    from dataclasses import is_dataclass

    name = f"{prefix}.{parts[0]}"
    known = [f.name for f in fields(cfg)]
    if parts[0] not in known:
        raise ConfigError(f"--set {name}: unknown field; {prefix} has {', '.join(known)}")
    current = getattr(cfg, parts[0])
    if len(parts) > 1:
        if not is_dataclass(current):
            raise ConfigError(f"--set {name}.{'.'.join(parts[1:])}: {name} has no fields")
        return replace(cfg, **{parts[0]: _replace_path(current, name, parts[1:], text)})
    if is_dataclass(current):
        raise ConfigError(f"--set {name}: a section; set one of its fields, e.g. {name}.{fields(current)[0].name}")
    return replace(cfg, **{parts[0]: _coerce(name, text, current)})


def config_from_dict(cls, d: dict):
    """A config dataclass back from its ``asdict`` (a checkpoint's record, an exported policy's metadata): nested
    configs rebuilt, lists turned back into tuples at every depth. A field the record lacks keeps its default (the
    record predates the field); a key with no field here is dropped (a record from later code). The config checks
    itself as it is made (ConfigError)."""
    default = cls()
    kwargs = {}
    for f in fields(cls):
        if f.name not in d:
            continue
        value, current = d[f.name], getattr(default, f.name)
        if is_dataclass(current) and isinstance(value, dict):
            kwargs[f.name] = config_from_dict(type(current), value)
        else:
            kwargs[f.name] = _as_tuples(value)
    return cls(**kwargs)


def _as_tuples(value):
    return tuple(_as_tuples(v) for v in value) if isinstance(value, (list, tuple)) else value
