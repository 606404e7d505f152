"""Griffe extension: constructor signatures for `equinox.Module` classes.

Equinox modules are dataclasses created at class-creation time, so static analysis
sees no `__init__` and the API pages would show no signature. For every concrete class
whose runtime object is a dataclass and which defines no `__init__` of its own in the
source, this builds one from `dataclasses.fields`, with the annotations as written in
the source (so `Param` stays `Param`, not its expansion).
"""

import dataclasses
import importlib
from typing import Any

import griffe


def _runtime_class(cls: griffe.Class) -> Any:
    try:
        module = importlib.import_module(cls.module.path)
    except Exception:  # a module that fails to import just keeps its static signature
        return None
    obj = module
    for part in cls.path[len(cls.module.path) + 1 :].split("."):
        obj = getattr(obj, part, None)
        if obj is None:
            return None
    return obj if isinstance(obj, type) else None


def _annotation(cls: griffe.Class, name: str, fallback: Any) -> Any:
    try:
        member = cls.all_members.get(name)
    except Exception:
        member = None
    if member is not None and getattr(member, "annotation", None) is not None:
        return member.annotation
    return getattr(fallback, "__name__", None) or str(fallback)


class EquinoxInit(griffe.Extension):
    def on_class(self, *, cls: griffe.Class, **kwargs: Any) -> None:
        if "__init__" in cls.members:
            return
        runtime = _runtime_class(cls)
        if runtime is None or not dataclasses.is_dataclass(runtime):
            return
        if getattr(runtime, "__abstractmethods__", None):
            return  # abstract base classes are not constructed by users
        params = [griffe.Parameter("self", kind=griffe.ParameterKind.positional_or_keyword)]
        for field in dataclasses.fields(runtime):
            if not field.init:
                continue
            if field.default is not dataclasses.MISSING:
                default = repr(field.default)
            elif field.default_factory is not dataclasses.MISSING:
                default = f"{getattr(field.default_factory, '__name__', 'factory')}()"
            else:
                default = None
            params.append(
                griffe.Parameter(
                    field.name,
                    annotation=_annotation(cls, field.name, field.type),
                    kind=griffe.ParameterKind.positional_or_keyword,
                    default=default,
                )
            )
        init = griffe.Function(
            "__init__", lineno=0, endlineno=0, parent=cls, parameters=griffe.Parameters(*params)
        )
        cls.set_member("__init__", init)
