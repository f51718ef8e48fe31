"""A tiny string registry: short names for the parts a model is composed of (encoders, decoders, heads,
renderers), for text encoders and for teachers. Every entry is built by something in ``src/`` (a registry name
is a valid value of the matching ``UniSplat`` argument; text encoders by ``build_text_encoder``, teachers by
``unisplat data teach``)."""

from __future__ import annotations

from typing import Any, Callable, Iterator, TypeVar

T = TypeVar("T")


class Registry:
    """Maps short names to classes or factories. Duplicate names raise; unknown names list the known ones."""

    def __init__(self, name: str) -> None:
        self.name = name
        self._items: dict[str, Any] = {}

    def register(self, name: str | None = None) -> Callable[[T], T]:
        """Decorator: ``@ENCODERS.register("vit_small")`` (the object's ``__name__`` when no name is given)."""

        def deco(obj: T) -> T:
            key = name or obj.__name__  # type: ignore[attr-defined]
            if key in self._items:
                raise KeyError(f"{self.name} registry: name {key!r} is already registered")
            self._items[key] = obj
            return obj

        return deco

    def get(self, name: str) -> Any:
        try:
            return self._items[name]
        except KeyError:
            known = ", ".join(sorted(self._items)) or "(none)"
            raise KeyError(f"{self.name} registry has no {name!r}; known: {known}") from None

    def build(self, name: str, **kwargs: Any) -> Any:
        """``get(name)(**kwargs)``."""
        return self.get(name)(**kwargs)

    def names(self) -> list[str]:
        return sorted(self._items)

    def __contains__(self, name: object) -> bool:
        return name in self._items

    def __iter__(self) -> Iterator[str]:
        return iter(self.names())

    def __len__(self) -> int:
        return len(self._items)

    def __repr__(self) -> str:
        return f"Registry({self.name!r}, {self.names()})"


ENCODERS = Registry("encoders")
DECODERS = Registry("decoders")
HEADS = Registry("heads")
RENDERERS = Registry("renderers")
TEXT_ENCODERS = Registry("text_encoders")
TEACHERS = Registry("teachers")

ALL_REGISTRIES = (ENCODERS, DECODERS, HEADS, RENDERERS, TEXT_ENCODERS, TEACHERS)

# Modules whose import fills the registries (``unisplat list`` imports them).
COMPONENT_MODULES = (
    "unisplat.render",
    "unisplat.models.unisplat",
    "unisplat.text",
    "unisplat.data.teachers.oracle",  # = unisplat.data.teachers.TEACHER_MODULES (tests/test_registries.py checks)
    "unisplat.data.teachers.vggt",
    "unisplat.data.teachers.clip_dense",
    "unisplat.data.teachers.lseg",
)
