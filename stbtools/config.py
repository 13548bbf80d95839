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
