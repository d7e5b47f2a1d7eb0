"""Typed configurations (frozen dataclasses) to plain dicts and back: the JSON of config files,
checkpoints and policy files.

It sits below every layer because the environment's, the learner's and the policy files'
configurations all go through it (training, the policy loader, evaluation, deployment).
"""

from __future__ import annotations

import dataclasses
import typing
from typing import Any

from bruce_rl.files import UserError


def to_dict(obj) -> Any:
    if dataclasses.is_dataclass(obj):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple):
        return [to_dict(x) for x in obj]
    return obj


def from_dict(cls, data: dict, where: str = ""):
    """Build dataclass ``cls`` from ``data``, refusing unknown keys (a typo must not pass silently)."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - names
    if unknown:
        raise UserError(f"unknown setting(s) {', '.join(sorted(where + k for k in unknown))}: "
                        f"valid keys at this level are {', '.join(sorted(names))}")
    kwargs = {}
    for k, v in data.items():
        t = hints[k]
        if dataclasses.is_dataclass(t):
            kwargs[k] = from_dict(t, v, f"{where}{k}.")
        elif typing.get_origin(t) is tuple:
            kwargs[k] = tuple(v)
        else:
            kwargs[k] = v
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as e:
        raise UserError(f"invalid configuration: {e}") from None
