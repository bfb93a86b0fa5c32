"""Reading a mode's dotted parameters (``sc.xi``, ``mm.scale``, ...) with clear errors.

Every mode gets the whole ``params`` mapping (the node and `evaluate` may pass the parameters of
several modes at once). A mode reads only the keys with its own prefix: an unknown key with that
prefix is an error (a typo such as ``sc.Xi`` must not be silently ignored), keys of other modes are
none of its business.
"""
from __future__ import annotations

import math
from typing import Any, Callable, Dict, Mapping, Optional, Sequence


def number(key: str, value: Any, low: Optional[float] = None, high: Optional[float] = None,
           low_open: bool = False, high_open: bool = False) -> float:
    """A finite float within bounds; numeric strings are accepted (YAML reads ``1e-12`` as text)."""
    if isinstance(value, bool):
        raise ValueError(f"parameter {key}: expected a number, got {value!r}")
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"parameter {key}: expected a number, got {value!r}") from None
    if not math.isfinite(x):
        raise ValueError(f"parameter {key}: must be finite, got {value!r}")
    if low is not None and (x < low or (low_open and x == low)):
        raise ValueError(f"parameter {key}: must be {'>' if low_open else '>='} {low}, got {x}")
    if high is not None and (x > high or (high_open and x == high)):
        raise ValueError(f"parameter {key}: must be {'<' if high_open else '<='} {high}, got {x}")
    return x


def boolean(key: str, value: Any) -> bool:
    """A bool; ``true`` / ``false`` (any case) as text too (a YAML file or a --param string)."""
    if isinstance(value, bool):
        return value
    text = str(value).strip().lower()
    if text in ("true", "false"):
        return text == "true"
    raise ValueError(f"parameter {key}: expected true or false, got {value!r}")


def choice(key: str, value: Any, options: Sequence[str]) -> str:
    text = str(value).strip().lower()
    if text not in options:
        raise ValueError(f"parameter {key}: must be one of {', '.join(options)}, got {value!r}")
    return text


def read(prefix: str, params: Optional[Mapping[str, Any]], defaults: Mapping[str, Any],
         validators: Mapping[str, Callable[[str, Any], Any]]) -> Dict[str, Any]:
    """The mode's parameters: its defaults overridden by ``params``, each validated.

    ``prefix`` is the mode name (``"sc"``); keys are returned with the prefix (``"sc.xi"``).
    """
    out = dict(defaults)
    head = prefix + "."
    for key, value in (params or {}).items():
        if not isinstance(key, str) or not key.startswith(head):
            continue
        if key not in defaults:
            raise ValueError(f"unknown parameter {key!r} for mode {prefix!r}; known: {', '.join(sorted(defaults))}")
        out[key] = value
    return {key: validators[key](key, value) for key, value in out.items()}
