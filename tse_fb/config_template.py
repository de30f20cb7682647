"""The comments of a config TOML, written from its dataclasses' field docs.

Each key's description lives once, in ``field(doc=...)``. This tool writes it as
the comment lines directly above the key (and above a nested table's header) in
a TOML such as ``configs/sim.toml``; values, other comments (the file's opening
comment, notes above a program's table, a note after a value) and blank lines stay
as they are. A comment block directly above a key is the tool's: put a free note
above a table header or part it from the key by a blank line. The dataclass of each table comes from
:data:`tse_fb.sysconfig.TABLES`.

    python -m tse_fb.config_template --check configs/sim.toml configs/lab.toml
    python -m tse_fb.config_template --write configs/sim.toml configs/lab.toml
"""
from __future__ import annotations

import argparse
import dataclasses
import fnmatch
import importlib
import re
import sys
import textwrap
import tomllib
import typing
from pathlib import Path

from .logs import write_line
from .sysconfig import TABLES

WIDTH = 100  # comment lines are wrapped at this column

_HEADER = re.compile(r"^\s*\[\[?\s*([^\]]+?)\s*\]\]?\s*(#.*)?$")
_KEY = re.compile(r'^(\s*)([A-Za-z0-9_-]+|"[^"]*")\s*=')


def _resolve(ref, path: str, table: dict):
    obj = ref
    if isinstance(ref, str):
        module, _, name = ref.partition(":")
        obj = importlib.import_module(module)
        for part in name.split("."):  # a class's attribute too: "module:Class.hook"
            obj = getattr(obj, part)
    if isinstance(obj, type) and dataclasses.is_dataclass(obj):
        return obj
    return obj(path, table)  # a hook: the dataclass a kind string chooses


def _dataclass_of(tp):
    """The dataclass in annotation ``tp`` (itself or inside ``X | None``), else None."""
    if dataclasses.is_dataclass(tp):
        return tp
    for a in typing.get_args(tp):
        if dataclasses.is_dataclass(a):
            return a
    return None


class Schema:
    """Finds the dataclass of any table path of a config file, and a key's field."""

    def __init__(self, data: dict, tables: dict = TABLES):
        self.data = data
        self.tables = tables

    def table(self, path: str) -> dict:
        t = self.data
        for part in path.split(".") if path else ():
            t = t.get(part, {}) if isinstance(t, dict) else {}
        return t if isinstance(t, dict) else {}

    def cls(self, path: str):
        """The dataclass of table ``path`` ("" the top level), or None if none is known."""
        if path in self.tables:
            return _resolve(self.tables[path], path, self.table(path))
        for pattern, ref in self.tables.items():
            if pattern and "*" in pattern and len(pattern.split(".")) == len(path.split(".")) and all(
                    fnmatch.fnmatchcase(p, q) for p, q in zip(path.split("."), pattern.split("."))):
                return _resolve(ref, path, self.table(path))
        parent, _, name = path.rpartition(".")
        f = self.field(parent, name) if path else None
        return _dataclass_of(typing.get_type_hints(self.cls(parent))[name]) if f is not None else None

    def field(self, path: str, key: str):
        """The dataclass field of ``key`` in table ``path``, or None."""
        try:
            cls = self.cls(path)
        except (ImportError, AttributeError) as exc:
            raise SystemExit(f"table [{path}]: {exc}") from None
        if cls is None:
            return None
        return next((f for f in dataclasses.fields(cls) if f.init and f.name == key), None)


def _comment(doc: str, indent: str) -> list[str]:
    return textwrap.wrap(doc, WIDTH - len(indent) - 2, break_long_words=False, break_on_hyphens=False,
                         initial_indent=f"{indent}# ", subsequent_indent=f"{indent}# ") if doc else []


def render(text: str, tables: dict = TABLES) -> tuple[str, list[str]]:
    """``text`` with each key's comment block written from its field doc, and the problems
    found: a table with no dataclass, a key with no field, a field without a doc."""
    schema = Schema(tomllib.loads(text), tables)
    lines = text.splitlines()
    out: list[str] = []
    problems: list[str] = []
    path = ""
    head = next((n for n, line in enumerate(lines) if not line.lstrip().startswith("#")), len(lines))
    out.extend(lines[:head])  # the file's header comment: never the tool's
    if head and head < len(lines) and lines[head].strip():
        out.append("")  # a blank line parts it from the first key's doc
    i = head
    while i < len(lines):
        line = lines[i]
        header, key = _HEADER.match(line), _KEY.match(line)
        if header or key:
            if header:
                parent, _, name = header.group(1).rpartition(".")
                path, indent = header.group(1), ""
                f = schema.field(parent, name) if parent else None
                owned = f is not None
                if schema.cls(path) is None:
                    problems.append(f"[{path}]: no dataclass reads this table")
            else:
                indent, name = key.group(1), key.group(2).strip('"')
                f = schema.field(path, name)
                owned = True
                if f is None:
                    problems.append(f"{path + '.' if path else ''}{name}: no such field "
                                    f"in [{path}]" if path else f"{name}: no such top-level key")
                elif not f.metadata.get("doc"):
                    problems.append(f"{path}.{name}: the field has no doc")
            if owned and f is not None:
                while len(out) > head and out[-1].lstrip().startswith("#"):
                    out.pop()  # the block above is the tool's: written again from the doc
                out.extend(_comment(f.metadata.get("doc", ""), indent))
            out.append(line)
            if key:  # a value over several lines (an array): copy it whole
                j = i + 1
                while j < len(lines) and not _parses("\n".join(lines[i:j])):
                    out.append(lines[j])
                    j += 1
                i = j
                continue
        else:
            out.append(line)
        i += 1
    return "\n".join(out) + ("\n" if text.endswith("\n") else ""), problems


def _parses(text: str) -> bool:
    try:
        tomllib.loads(text)
    except tomllib.TOMLDecodeError:
        return False
    return True


def missing_required(text: str, tables: dict = TABLES) -> list[str]:
    """Required fields (no default) of the tables present in ``text`` that it leaves out."""
    schema = Schema(tomllib.loads(text), tables)
    out = []

    def walk(path: str, table: dict):
        cls = schema.cls(path)
        if cls is not None:
            for f in dataclasses.fields(cls):
                if f.init and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING \
                        and f.name not in table:
                    out.append(f"{path + '.' if path else ''}{f.name}")
        for k, v in table.items():
            if isinstance(v, dict):
                walk(f"{path}.{k}" if path else k, v)

    walk("", schema.data)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tse_fb.config_template", description=__doc__.splitlines()[0])
    mode = ap.add_mutually_exclusive_group(required=True)
    mode.add_argument("--check", action="store_true", help="exit 1 if a file's comments differ from the docs")
    mode.add_argument("--write", action="store_true", help="rewrite the comments from the docs")
    ap.add_argument("files", nargs="+", type=Path)
    args = ap.parse_args(argv)
    bad = 0
    for path in args.files:
        text = path.read_text()
        new, problems = render(text)
        for p in problems:
            write_line(f"{path}: {p}")
        bad |= bool(problems)
        if new != text:
            if args.write:
                path.write_text(new)
                print(f"{path}: comments written from the field docs")
            else:
                write_line(f"{path}: comments differ from the field docs (run with --write)")
                bad = 1
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
