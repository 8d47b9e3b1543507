"""YAML presets for a command's options: ``--config FILE`` sets defaults, flags on the command line win.

A preset is a mapping from option names (``mode``, ``time_range``, ``map-source`` or ``map_source``,
...) to values, e.g. ``configs/run/zurich_city_04a.yaml``. Values go through the option's own type
and choices, so a preset is checked exactly like the command line; an unknown key is an error that
lists the known ones. :func:`write_resolved` writes a run's resolved options back in the same form,
so ``--config <run folder>/config.yaml`` repeats a run.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import yaml

from core.errors import ConfigError, InputError

# Options that name this run's own output, never copied from one run's config into another
NOT_IN_PRESETS = ("config", "out")


def _options(parser: argparse.ArgumentParser) -> dict[str, argparse.Action]:
    return {
        a.dest: a
        for a in parser._actions  # argparse has no public list of its actions
        if a.dest not in (argparse.SUPPRESS, "help", *NOT_IN_PRESETS) and a.option_strings
    }


def _convert(action: argparse.Action, value: Any, where: str) -> Any:
    flag = action.option_strings[0]
    if action.nargs == 0 or isinstance(action, argparse.BooleanOptionalAction):
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: {flag} takes true or false, got {value!r}")
        return value
    if value is None:
        return None
    if isinstance(action.nargs, int):
        if not isinstance(value, list) or len(value) != action.nargs:
            raise ConfigError(f"{where}: {flag} takes a list of {action.nargs} values, got {value!r}")
        return [_convert_one(action, v, where, flag) for v in value]
    return _convert_one(action, value, where, flag)


def _convert_one(action: argparse.Action, value: Any, where: str, flag: str) -> Any:
    if isinstance(value, dict | list):
        raise ConfigError(f"{where}: {flag} takes one value, got {value!r}")
    try:
        converted = action.type(str(value)) if action.type is not None else str(value)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {flag} {value!r}: {exc}") from exc
    if action.choices is not None and converted not in action.choices:
        raise ConfigError(f"{where}: {flag} must be one of {list(action.choices)}, got {value!r}")
    return converted


def load_preset(parser: argparse.ArgumentParser, path: Path) -> dict[str, Any]:
    """The preset in ``path`` as parser defaults (dest -> converted value)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"--config {path}: no such file (presets live in configs/run/)")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise InputError(f"--config {path} is not valid YAML: {exc}") from exc
    if not isinstance(data, dict):
        raise InputError(f"--config {path} must hold a mapping of option names to values")
    options = _options(parser)
    values = {}
    for key, value in data.items():
        dest = str(key).replace("-", "_")
        if dest not in options:
            if dest in NOT_IN_PRESETS:
                raise ConfigError(f"{path}: {key!r} names the run's own output; pass it on the command line")
            raise ConfigError(f"{path}: unknown option {key!r}; known: {', '.join(sorted(options))}")
        values[dest] = _convert(options[dest], value, str(path))
    return values


def parse_with_preset(parser: argparse.ArgumentParser, argv: list[str] | None) -> argparse.Namespace:
    """Parse ``argv``; the file of its ``--config`` (if any) supplies the defaults."""
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--config", type=Path)
    known, _ = pre.parse_known_args(argv)
    if known.config is not None:
        parser.set_defaults(**load_preset(parser, known.config))
    return parser.parse_args(argv)


def resolved_options(parser: argparse.ArgumentParser, args: argparse.Namespace) -> dict[str, Any]:
    """The run's options in preset form (YAML-ready values, hyphenated names as on the command line)."""
    out = {}
    for dest in _options(parser):
        value = getattr(args, dest)
        if isinstance(value, Path):
            value = str(value)
        elif isinstance(value, list | tuple):
            value = [str(v) if isinstance(v, Path) else v for v in value]
        out[dest.replace("_", "-")] = value
    return out


def write_resolved(path: Path, parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Write the resolved options as a preset (``config`` and ``out`` as a comment)."""
    header = f"# resolved options of this run (--out {args.out}; preset: {args.config})\n"
    path.write_text(header + yaml.safe_dump(resolved_options(parser, args), sort_keys=False))
