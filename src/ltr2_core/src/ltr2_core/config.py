"""Config I/O shared by every package: the repository's ``config/`` folder, YAML files and
sections, and dotted-key overrides (``{"radar.fading_sigma_db": 6}``) from the CLI or launch
arguments.

Each package keeps its own pydantic schema, and the schema holds every default (with the
doc comment that explains it): ``config/ltr2.yaml`` keeps only what differs from them.
:func:`load_section` is the one way a section becomes its model (``ltr2 config show`` prints
the result), so every config is read and overridden the same way.

Override semantics (one for every loader): a dotted key (``"adpgicp.range_sigma_m"``,
optionally with the section's name in front) names a field of the section's full tree, its
defaults included, so a key the YAML leaves out is settable too; an unknown key raises
``KeyError`` (never silently adds a key); the value replaces the field's whole value and is
then validated by the model. Values are used as given: the CLI's ``--set KEY=VALUE`` parses
its text as a YAML scalar first (:func:`ltr2_core.validate.override`), a ROS ``~overrides``
parameter as a YAML mapping (:func:`flatten_overrides`).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, TypeVar

import yaml
from pydantic import BaseModel

M = TypeVar("M", bound=BaseModel)


def default_config_dir() -> Path:
    """The repository's ``config/`` (or ``$LTR2_CONFIG_DIR``)."""
    env = os.environ.get("LTR2_CONFIG_DIR")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[4] / "config"


def read_yaml(path: Path) -> dict[str, Any]:
    """A YAML file that must hold a mapping (one-line errors for a missing or odd file)."""
    try:
        with open(path) as f:
            data = yaml.safe_load(f) or {}
    except FileNotFoundError as exc:
        raise FileNotFoundError(f"config file not found: {path}") from exc
    if not isinstance(data, dict):
        raise ValueError(f"config file {path} does not hold a mapping")
    return data


def read_section(path: Path | str | None, section: str, filename: str = "ltr2.yaml") -> dict[str, Any]:
    """Section ``section`` of ``path`` (a YAML file, or a directory holding ``filename``;
    default: the repository's config dir). A missing section is an empty mapping."""
    p = Path(path) if path is not None else default_config_dir()
    if p.is_dir():
        p = p / filename
    data = read_yaml(p).get(section) or {}
    if not isinstance(data, dict):
        raise ValueError(f"config file {p}: '{section}' is not a mapping")
    return data


def flatten_overrides(value: Any, prefix: str = "", what: str = "config keys") -> dict[str, Any]:
    """Nested or dotted override mappings (or their YAML text, as a ROS ``~overrides``
    parameter holds them) -> ``{"a.b": value}`` for :func:`apply_overrides`. ``what`` names
    the keys in the error of anything that is not a mapping."""
    if value is None or value == "":
        return {}
    if isinstance(value, str):
        try:
            value = yaml.safe_load(value)
        except yaml.YAMLError as exc:
            raise ValueError(f"~overrides is not YAML: {' '.join(str(exc).split())}") from None
        if value is None:
            return {}
    if not isinstance(value, dict):
        raise ValueError(f"~overrides must be a mapping of {what} (got {value!r})")
    out: dict[str, Any] = {}
    for key, v in value.items():
        name = f"{prefix}{key}"
        if isinstance(v, dict) and v:
            out.update(flatten_overrides(v, name + ".", what))
        else:
            out[name] = v
    return out


def apply_overrides(tree: dict[str, Any], overrides: dict[str, Any] | None, prefix: str | None = None) -> None:
    """Set dotted keys (``"radar.fading_sigma_db"``) in a config tree; unknown keys raise
    KeyError. With ``prefix``, keys may also carry it (``"registration.voxel_m"``)."""
    for dotted, value in (overrides or {}).items():
        keys = dotted.split(".")
        if prefix and keys[0] == prefix and len(keys) > 1:
            keys = keys[1:]
        name = ".".join(([prefix] if prefix else []) + keys)
        node = tree
        for key in keys[:-1]:
            if not isinstance(node.get(key), dict):
                raise KeyError(f"unknown config key '{name}'")
            node = node[key]
        if keys[-1] not in node:
            raise KeyError(f"unknown config key '{name}'")
        node[keys[-1]] = value


def build_model(model: type[M], tree: dict[str, Any], overrides: dict[str, Any] | None = None,
                prefix: str | None = None) -> M:
    """``model`` from a raw config tree with dotted overrides (the module's semantics): the
    tree is validated with its defaults filled in, the overrides set on that full tree
    (:func:`apply_overrides`), and the result validated again."""
    full = model(**tree).model_dump()
    apply_overrides(full, overrides, prefix=prefix)
    return model(**full)


def load_section(name: str, model: type[M], path: Path | str | None = None,
                 overrides: dict[str, Any] | None = None) -> M:
    """Section ``name`` of ``config/ltr2.yaml`` (or of ``path``: a YAML file or a directory
    holding ``ltr2.yaml``) as ``model``, with dotted ``overrides`` relative to the section or
    prefixed with ``name.`` (``{"voxel_m": 0.2}`` or ``{"registration.voxel_m": 0.2}``).

    A missing section gives the model's defaults. An unknown override key raises
    ``KeyError``; a value the model refuses (from the file or an override) raises pydantic's
    ``ValidationError``, which :func:`ltr2_core.validate.check_config` turns into one line.
    """
    return build_model(model, read_section(path, name), overrides, prefix=name)
