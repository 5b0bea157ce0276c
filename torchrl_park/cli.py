"""Command lines from option dataclasses: each field becomes a flag, its docstring the help.

(``field(metadata={"help": ...})`` works too; a field without a default is a required flag.)

The recipes keep CleanRL's shape (one ``@dataclass`` of options, a docstring under each field)
without another dependency; ``--help`` lists every option with its default.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import textwrap
import types
import typing


def field_docs(cls) -> dict[str, str]:
    """The string literal under each annotated field of ``cls`` (attribute docstrings)."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body
    docs = {}
    for node, following in zip(body, body[1:], strict=False):
        if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)
                and isinstance(following, ast.Expr) and isinstance(following.value, ast.Constant)
                and isinstance(following.value.value, str)):
            docs[node.target.id] = " ".join(following.value.value.split())
    return docs


def _scalar_type(annotation):
    """``int`` for ``int``, ``int | None`` or ``Optional[int]``; the callable argparse converts with."""
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        return args[0] if len(args) == 1 else str
    return annotation


def _none_or(convert):
    def parse(text: str):
        return None if text.lower() == "none" else convert(text)
    parse.__name__ = getattr(convert, "__name__", "value")
    return parse


def parse_dataclass(cls, argv: list[str] | None = None, description: str | None = None):
    """Parse ``argv`` into an instance of the dataclass ``cls``."""
    docs = field_docs(cls)
    hints = typing.get_type_hints(cls)
    parser = argparse.ArgumentParser(description=description,
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    for f in dataclasses.fields(cls):
        flag = "--" + f.name.replace("_", "-")
        if f.default is not dataclasses.MISSING:
            extra = {"default": f.default}
        elif f.default_factory is not dataclasses.MISSING:
            extra = {"default": f.default_factory()}
        else:
            extra = {"required": True}
        kind = _scalar_type(hints[f.name])
        # argparse %-formats help strings: a literal "8% slower" would print its parameter dict.
        help_text = (f.metadata.get("help") or docs.get(f.name, "")).replace("%", "%%")
        if kind is bool:
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, help=help_text, **extra)
            continue
        convert = kind if kind in (int, float, str) else str
        if typing.get_origin(hints[f.name]) in (typing.Union, types.UnionType):
            convert = _none_or(convert)
        parser.add_argument(flag, type=convert, help=help_text, **extra,
                            metavar=kind.__name__.upper() if isinstance(kind, type) else "VALUE")
    return cls(**vars(parser.parse_args(argv)))


def check_choice(name: str, value, allowed):
    """``value`` if it is one of ``allowed``, else a ValueError naming the option and the choices."""
    if value not in allowed:
        raise ValueError(f"unknown {name} {value!r}; allowed: {list(allowed)}")
    return value
