"""Models composed of parts: each part records the arguments it was built with, so a composed model can
write itself as a class-path tree and be rebuilt from that tree without the YAML (DESIGN §5).

A part class is decorated with :func:`records_init`; :func:`part_tree` writes ``{"class_path", "init_args"}``
of a built part without the arguments the composing model supplied (widths, image size: they are knobs of
the whole model, not of the part); :func:`part_factory` turns such a tree back into the factory the model
calls. Only classes inside the ``unisplat`` package are resolved, so a checkpoint names code and never
brings any.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
import inspect
from typing import Any, Callable, Iterable

PACKAGE = "unisplat"


def records_init(cls: type) -> type:
    """Class decorator: after ``__init__`` the instance holds ``init_args`` (every argument, defaults applied)."""
    init = cls.__init__
    signature = inspect.signature(init)

    @functools.wraps(init)
    def wrapper(self, *args: Any, **kwargs: Any) -> None:
        bound = signature.bind(self, *args, **kwargs)
        bound.apply_defaults()
        arguments = {k: v for k, v in bound.arguments.items() if k != "self"}
        init(self, *args, **kwargs)
        self.__dict__["init_args"] = arguments
        self.__dict__["_init_class"] = cls

    cls.__init__ = wrapper  # type: ignore[method-assign]
    return cls


def class_path(obj_or_cls: Any) -> str:
    cls = obj_or_cls if isinstance(obj_or_cls, type) else type(obj_or_cls)
    return f"{cls.__module__}.{cls.__qualname__}"


def plain(value: Any) -> Any:
    """Tuples to lists, dataclasses to class-path trees: a value YAML/JSON and ``torch.load(weights_only=True)``
    can hold."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {"class_path": class_path(value),
                "init_args": {f.name: plain(getattr(value, f.name)) for f in dataclasses.fields(value) if f.init}}
    if isinstance(value, (tuple, list)):
        return [plain(v) for v in value]
    if isinstance(value, dict):
        return {str(k): plain(v) for k, v in value.items()}
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    raise TypeError(f"composition: cannot write a value of type {type(value).__name__} into a config tree")


def part_tree(part: Any, supplied: Iterable[str] = (), drop: dict[str, Any] | None = None) -> dict[str, Any]:
    """``{"class_path", "init_args"}`` of a built part, without the ``supplied`` arguments; ``drop`` replaces
    arguments by fixed values (e.g. a pretrained-weights path by None: the weights travel in the checkpoint)."""
    if getattr(part, "_init_class", None) is not type(part):
        raise TypeError(
            f"composition: {class_path(part)} does not record its constructor arguments; decorate the class "
            "with unisplat.composition.records_init"
        )
    args = {k: v for k, v in part.init_args.items() if k not in set(supplied)}
    args.update(drop or {})
    return {"class_path": class_path(part), "init_args": plain(args)}


def resolve_class(path: Any, where: str) -> type:
    """The class at ``path`` (``module.Class``), which must lie inside the ``unisplat`` package."""
    if not isinstance(path, str) or "." not in path:
        raise ValueError(f"{where}: class_path must be a dotted 'module.Class' string, got {path!r}")
    if path.split(".", 1)[0] != PACKAGE:
        raise ValueError(f"{where}: class_path {path!r} is outside the {PACKAGE} package; refusing to import it")
    module_name, _, name = path.rpartition(".")
    try:
        obj = getattr(importlib.import_module(module_name), name)
    except (ImportError, AttributeError) as err:
        raise ValueError(f"{where}: class_path {path!r} does not name a class ({err})") from err
    if not isinstance(obj, type):
        raise ValueError(f"{where}: class_path {path!r} is not a class")
    return obj


def is_tree(value: Any) -> bool:
    return isinstance(value, dict) and "class_path" in value


def build_value(value: Any, where: str) -> Any:
    """Nested class-path trees to objects (e.g. ``RasterSettings``); lists and plain values pass."""
    if is_tree(value):
        cls = resolve_class(value["class_path"], where)
        args = value.get("init_args", {}) or {}
        return cls(**{k: build_value(v, f"{where}.{k}") for k, v in args.items()})
    if isinstance(value, list):
        return [build_value(v, where) for v in value]
    return value


def part_factory(tree: Any, where: str) -> Callable[..., Any] | Any:
    """The factory a class-path tree names (its class with the tree's init_args bound); other values pass."""
    if not is_tree(tree):
        return tree
    cls = resolve_class(tree["class_path"], where)
    args = {k: build_value(v, f"{where}.{k}") for k, v in (tree.get("init_args") or {}).items()}
    return functools.partial(cls, **args)


__all__ = ["build_value", "class_path", "part_factory", "part_tree", "plain", "records_init", "resolve_class"]
