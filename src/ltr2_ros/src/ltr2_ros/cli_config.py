"""``ltr2 config show``: the effective config (the models' defaults, then ``config/ltr2.yaml``,
then ``--set`` overrides) as YAML, so what a run uses is visible without reading the schemas."""

from __future__ import annotations

import argparse
import importlib
from pathlib import Path
from typing import Any

from ltr2_core.validate import ConfigError, check_config
from ltr2_ros.cli_tools import ToolError, config_path, parse_set

#: every section of ``config/ltr2.yaml`` and the model that reads it (``module:Class``, imported
#: only when shown), in the file's order
SECTIONS: dict[str, str] = {
    "doppler": "ltr2_cmr.doppler:DopplerConfig",
    "preprocess": "ltr2_cmr.preprocess:PreprocessConfig",
    "registration": "ltr2_cmr.registration.base:RegistrationConfig",
    "teach": "ltr2_ros.teach:TeachConfig",
    "repeat": "ltr2_ros.repeat_config:RepeatConfig",
    "finetune": "ltr2_cmr.finetune.config:FinetuneConfig",
}

DESCRIPTION = """Print the effective config as YAML: every field of each section of config/ltr2.yaml,
the model's default where the file leaves it out, with the --set overrides applied.

  ltr2 config show [--section NAME] [--set SECTION.KEY=VALUE ...] [--config PATH]

Without --section every section is shown and each --set key starts with its section's name;
with --section the key may also be relative to it. Values are YAML (numbers, lists, null)."""


def section_model(name: str) -> Any:
    """The pydantic model that reads section ``name``."""
    module, cls = SECTIONS[name].split(":")
    return getattr(importlib.import_module(module), cls)


def effective_config(sections: list[str], overrides: list[Any], path: Path | str | None = None,
                     source: str = "config config/ltr2.yaml") -> dict[str, dict[str, Any]]:
    """``{section: its model_dump}`` of ``sections`` read from ``path`` (default: the repository's
    ``config/ltr2.yaml``) with ``overrides`` (``(key, value)`` pairs); one section named: keys
    may be relative to it, else each key starts with a section's name. Refusals: ToolError."""
    from ltr2_core.config import load_section

    per_section: dict[str, list[Any]] = {name: [] for name in sections}
    for item in overrides:
        head = str(item[0]).split(".", 1)[0]
        if head in per_section:
            per_section[head].append(item)
        elif len(sections) == 1:
            per_section[sections[0]].append(item)
        else:
            text = getattr(item, "text", None) or f"{item[0]}={item[1]}"
            raise ToolError(f"--set {text}: unknown section '{head}' (known: {', '.join(sections)})")
    out: dict[str, dict[str, Any]] = {}
    for name in sections:
        model = section_model(name)
        try:
            cfg = check_config(lambda o, n=name, m=model: load_section(n, m, path, o), per_section[name],
                               model=model, section=name, source=source)
        except ConfigError as exc:
            raise ToolError(str(exc)) from None
        out[name] = cfg.model_dump(mode="json")
    return out


def to_yaml(tree: dict[str, Any]) -> str:
    """``tree`` as block YAML in its own key order, lists of plain values on one line (as
    ``config/ltr2.yaml`` writes them)."""
    import yaml

    class Dumper(yaml.SafeDumper):
        pass

    def represent_list(dumper: yaml.SafeDumper, data: list[Any]) -> yaml.Node:
        flat = all(not isinstance(v, (dict, list)) for v in data)
        return dumper.represent_sequence("tag:yaml.org,2002:seq", data, flow_style=flat)

    Dumper.add_representer(list, represent_list)
    return yaml.dump(tree, Dumper=Dumper, sort_keys=False, default_flow_style=False, width=100)


def run_config_show(args: argparse.Namespace) -> int:
    sections = [args.section] if args.section else list(SECTIONS)
    source = f"config {args.config}" if args.config else "config config/ltr2.yaml"
    print(to_yaml(effective_config(sections, args.overrides, args.config, source)), end="")
    return 0


def add_config_parser(sub: argparse._SubParsersAction) -> None:
    config = sub.add_parser("config", help="the effective config (defaults, config/ltr2.yaml, --set)",
                            description="Inspect the configuration the pipelines run with.")
    config_sub = config.add_subparsers(dest="config_command", required=True)
    show = config_sub.add_parser("show", help="print the effective config as YAML", description=DESCRIPTION,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    show.add_argument("--section", choices=list(SECTIONS), default=None, help="only this section")
    show.add_argument("--set", dest="overrides", type=parse_set, action="append", default=[],
                      metavar="SECTION.KEY=VALUE", help="override a key (repeatable)")
    show.add_argument("--config", type=config_path, default=None, metavar="PATH",
                      help="an ltr2.yaml file or the directory holding one (default: the repository's)")
    show.set_defaults(func=run_config_show)
