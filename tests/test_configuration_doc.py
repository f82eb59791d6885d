"""docs/configuration.md against the code: every TOML key (config._SECTIONS) and every flag of every
``rta-service`` sub-command (the real parsers of ``rta_service.cli.build_parser()``) is documented,
nothing documented is gone from the code, and each documented default and type is the code's."""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import re

from rta_service.cli import build_parser
from rta_service.service import config as C

DOC = pathlib.Path(__file__).resolve().parents[1] / "docs" / "configuration.md"


def _cells(line: str) -> list[str]:
    """A markdown table row's cells (``\\|`` inside a cell is not a separator)."""
    return [c.strip() for c in re.split(r"(?<!\\)\|", line.strip())[1:-1]]


def documented(text: str) -> tuple[dict[tuple[str, str], list[str]], dict[str, dict[str, list[str]]]]:
    """(TOML (section, key) -> row cells, command path -> flag -> row cells) as the page has them."""
    toml: dict[tuple[str, str], list[str]] = {}
    flags: dict[str, dict[str, list[str]]] = {}
    command = None
    for line in text.splitlines():
        m = re.match(r"^### `rta-service (.+)`\s*$", line)
        if m:
            command = m.group(1)
            flags.setdefault(command, {})
            continue
        if line.startswith("## "):
            command = None
        if not line.startswith("| `"):
            continue
        cells = _cells(line)
        name = cells[0].strip("`")
        t = re.match(r"^\[(\w+)\] (\w+)$", name)
        if t and command is None:
            toml[(t.group(1), t.group(2))] = cells
        elif command is not None:
            flags[command][name] = cells
    return toml, flags


def parsers() -> dict[str, argparse.ArgumentParser]:
    """Every sub-command's parser that has flags of its own, by its command path ("fmu build")."""
    out: dict[str, argparse.ArgumentParser] = {}

    def walk(p, path):
        own = [a for a in p._actions if not isinstance(a, (argparse._SubParsersAction, argparse._HelpAction))]
        if path and own:
            out[" ".join(path)] = p
        for sub in (a for a in p._actions if isinstance(a, argparse._SubParsersAction)):
            for name, sp in sub.choices.items():
                walk(sp, path + [name])

    walk(build_parser(), [])
    return out


def flag_name(a: argparse.Action) -> str:
    return a.option_strings[0] if a.option_strings else a.dest.upper()  # a positional: its dest, upper case


def _toml_literal(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (str, list)):
        return json.dumps(v)
    if isinstance(v, dict):
        return "{}" if not v else json.dumps(v)
    return repr(v)


def toml_defaults() -> dict[tuple[str, str], object]:
    """The defaults of the keys that map one-to-one onto a ServiceConfig field (None: no default)."""
    cfg = C.ServiceConfig()
    out = {("service", "name"): cfg.name, ("service", "warmup"): cfg.warmup,
           ("service", "watchdog_period"): cfg.watchdog_period, ("filter", "kind"): cfg.filter_kind,
           ("filter", "options"): cfg.filter_options, ("scenario", "options"): cfg.scenario_options,
           ("agents", "deadline"): cfg.deadline, ("agents", "deadlines"): cfg.deadlines,
           ("agents", "part_deadlines"): cfg.part_deadlines, ("fail_safe", "kind"): cfg.fail_safe}
    for section, obj in (("zenoh", cfg.zenoh), ("audit", cfg.audit)):
        for f in dataclasses.fields(obj):
            out[(section, f.name)] = getattr(obj, f.name)
    return out


def problems(text: str) -> list[str]:
    """Every difference between the page and the code (empty: they agree)."""
    toml, flags = documented(text)
    out = []
    schema = {(s, k) for s, keys in C._SECTIONS.items() for k in keys}
    out += [f"TOML key [{s}] {k} is not documented" for s, k in sorted(schema - set(toml))]
    out += [f"TOML key [{s}] {k} is documented but not in config.py" for s, k in sorted(set(toml) - schema)]
    for key, value in toml_defaults().items():
        if key in toml and value is not None and f"`{_toml_literal(value)}`" not in toml[key][2]:
            out.append(f"TOML key [{key[0]}] {key[1]}: documented default {toml[key][2]!r}, code {_toml_literal(value)}")
    code = parsers()
    out += [f"command 'rta-service {c}' is not documented" for c in sorted(set(code) - set(flags))]
    out += [f"command 'rta-service {c}' is documented but not in the CLI" for c in sorted(set(flags) - set(code))]
    for command in sorted(set(code) & set(flags)):
        actions = {flag_name(a): a for a in code[command]._actions if not isinstance(
            a, (argparse._SubParsersAction, argparse._HelpAction))}
        doc = flags[command]
        out += [f"rta-service {command} {f}: not documented" for f in actions if f not in doc]
        out += [f"rta-service {command} {f}: documented but not a flag" for f in doc if f not in actions]
        for f in set(actions) & set(doc):
            a, (_, typ, default, effect) = actions[f], doc[f][:4]
            if isinstance(a, argparse._StoreTrueAction):
                if typ != "switch" or default != "off":
                    out.append(f"rta-service {command} {f}: a switch, default off (documented {typ!r}, {default!r})")
            elif a.default is not None and f"`{a.default}`" not in default:
                out.append(f"rta-service {command} {f}: documented default {default!r}, code `{a.default}`")
            want = {int: "integer", float: "number"}.get(a.type)
            if want and want not in typ:
                out.append(f"rta-service {command} {f}: type {typ!r}, code {want}")
            for choice in a.choices or ():
                if f"`{choice}`" not in typ:
                    out.append(f"rta-service {command} {f}: choice {choice!r} not in its type {typ!r}")
            if isinstance(a, argparse._AppendAction) and "repeatable" not in typ:
                out.append(f"rta-service {command} {f}: repeatable, documented {typ!r}")
            if not effect:
                out.append(f"rta-service {command} {f}: no effect described")
    return out


def test_the_page_and_the_code_agree():
    assert problems(DOC.read_text()) == []


def test_the_check_finds_a_missing_a_stale_and_a_wrong_entry():
    text = DOC.read_text()
    lines = text.splitlines()
    gone = [ln for ln in lines if not ln.startswith("| `--lease-ms`") and not ln.startswith("| `[zenoh] keep_alive`")]
    found = problems("\n".join(gone))
    assert "TOML key [zenoh] keep_alive is not documented" in found
    assert "rta-service serve --lease-ms: not documented" in found and "rta-service router --lease-ms: not documented" in found
    stale = text.replace("| `--no-warmup` |", "| `--no-such-flag` | switch | off | x |\n| `--no-warmup` |", 1)
    stale = stale.replace("| `[service] warmup` |", "| `[service] gone` | bool | `true` | x |\n| `[service] warmup` |", 1)
    found = problems(stale)
    assert "rta-service serve --no-such-flag: documented but not a flag" in found
    assert "TOML key [service] gone is documented but not in config.py" in found
    wrong = text.replace("| `[zenoh] lease_ms` | integer, 100 to 600000 | `1000` |", "| `[zenoh] lease_ms` | integer | `10000` |")
    assert any("[zenoh] lease_ms: documented default" in p for p in problems(wrong))
    wrong = re.sub(r"(\| `--samples` \| integer \| )`1000`", r"\1`100`", text, count=1)
    assert any("--samples: documented default" in p for p in problems(wrong))


def test_every_sub_command_is_covered():
    """The parsers walked are the CLI's (a sub-command added anywhere is seen)."""
    code = parsers()
    for command in ("serve", "router", "replay", "health", "cosim", "demo", "demo mavlink", "fmu build", "check",
                    "simulate", "verify", "example"):
        assert command in code
    assert "--filter" in {flag_name(a) for a in code["serve"]._actions}
