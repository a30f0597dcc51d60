"""The one check of every ``Literal[...]`` setting of the dataclass configs, at construction.

A config class lists its choices in its annotations (``kind: Literal["uniform", "occupancy"] =
"occupancy"``) and inherits :class:`Choices`, whose ``__post_init__`` refuses a value outside them
with one line that names the class, the setting and what it may be. Nothing else checks a choice.
"""

from __future__ import annotations

import dataclasses
import typing

from ppo_nerf.errors import PPONeRFError


def literal_choices(hint) -> tuple:
    """The values a ``Literal[...]`` (or ``Optional[Literal[...]]``) annotation allows; () for any other."""
    if typing.get_origin(hint) is typing.Literal:
        return typing.get_args(hint)
    if typing.get_origin(hint) is typing.Union:
        inner = [a for a in typing.get_args(hint) if a is not type(None)]
        if len(inner) == 1 and typing.get_origin(inner[0]) is typing.Literal:
            return typing.get_args(inner[0]) + (None,)
    return ()


def choices_of(cls: type) -> dict[str, tuple]:
    """Setting name -> allowed values, for each ``Literal`` field of the dataclass ``cls``."""
    hints = typing.get_type_hints(cls)
    return {f.name: literal_choices(hints[f.name]) for f in dataclasses.fields(cls) if literal_choices(hints[f.name])}


def check_choices(cfg) -> None:
    """PPONeRFError where a ``Literal`` setting of the dataclass instance ``cfg`` holds another value."""
    for name, allowed in choices_of(type(cfg)).items():
        value = getattr(cfg, name)
        if value not in allowed:
            raise PPONeRFError(f"{type(cfg).__name__}.{name}: unknown {value!r}; choose one of "
                               f"{', '.join(repr(a) for a in allowed)}")


class Choices:
    """Mixin of a dataclass config: its ``Literal`` settings are checked when it is made."""

    def __post_init__(self) -> None:
        check_choices(self)
