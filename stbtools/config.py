"""Stage configs: frozen dataclasses whose field docstrings are the documentation.

One definition serves three uses: defaults in the library, options (with help text) on the command
line, and the record saved next to every output.
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import inspect
import textwrap
import typing
from typing import Any

from stbtools.errors import ConfigError


@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """The docstring written under each field of a dataclass, by field name."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body  # type: ignore[attr-defined]
    docs = {}
    for node, following in zip(body, body[1:]):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(node.target, ast.Name)
            and isinstance(following, ast.Expr)
            and isinstance(following.value, ast.Constant)
            and isinstance(following.value.value, str)
        ):
            docs[node.target.id] = " ".join(following.value.value.split())
    return docs


def to_dict(config: Any) -> dict:
    """A config as a JSON-ready dict."""
    return dataclasses.asdict(config)


def from_dict(cls: type, data: dict, source: str = "config") -> Any:
    """Build ``cls`` from ``data``, naming any unknown key or value of the wrong type."""
    hints = typing.get_type_hints(cls)
    values = {}
    for key, value in data.items():
        if key not in hints:
            known = ", ".join(f.name for f in dataclasses.fields(cls))
            raise ConfigError(f"{source}: unknown key '{key}' (known: {known})")
        expected = hints[key]
        choices = typing.get_args(expected) if typing.get_origin(expected) is typing.Literal else None
        if choices is not None:
            if value not in choices:
                raise ConfigError(f"{source}: '{key}' must be one of {', '.join(map(str, choices))}, got {value!r}")
        elif expected is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        elif not isinstance(value, expected) or (expected is int and isinstance(value, bool)):
            raise ConfigError(f"{source}: '{key}' must be {expected.__name__}, got {type(value).__name__} {value!r}")
        values[key] = value
    return cls(**values)


def cli_options(*classes: type):
    """Decorate a typer command so that every field of each config class becomes an option
    (``voxel_size_m`` -> ``--voxel-size-m``, help from the field's docstring); the command receives
    the built configs as ``configs``."""
    import typer

    def decorate(fn):
        signature = inspect.signature(fn)
        params = [p for p in signature.parameters.values() if p.name != "configs"]
        names = [f.name for cls in classes for f in dataclasses.fields(cls)] + [p.name for p in params]
        clashes = sorted({n for n in names if names.count(n) > 1})
        if clashes:
            raise TypeError(f"option names used twice: {', '.join(clashes)}")
        for cls in classes:
            docs, hints = field_docs(cls), typing.get_type_hints(cls)
            for f in dataclasses.fields(cls):
                option = typer.Option(f.default, help=docs.get(f.name, ""), rich_help_panel=cls.__name__)
                params.append(
                    inspect.Parameter(f.name, inspect.Parameter.KEYWORD_ONLY, default=option, annotation=hints[f.name])
                )

        @functools.wraps(fn)
        def wrapper(*args, **kwargs):
            configs = [cls(**{f.name: kwargs.pop(f.name) for f in dataclasses.fields(cls)}) for cls in classes]
            return fn(*args, configs=configs, **kwargs)

        wrapper.__signature__ = signature.replace(parameters=params)  # type: ignore[attr-defined]
        return wrapper

    return decorate
