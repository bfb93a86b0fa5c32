"""Robust modes, by name. Each module holds one mode; `make_mode` is the only factory."""
from __future__ import annotations

from typing import Any, Callable, Dict, Mapping

from .base import Decision, LoopClosure, RobustMode, Selection, State
from .consensus import ConsensusMode
from .dcs import DynamicCovarianceScalingMode
from .gauss import GaussMode
from .mm import MaxMixtureMode
from .rrr import RRRMode
from .sc import SwitchableConstraintsMode

MODES: Dict[str, Callable[..., RobustMode]] = {
    "gauss": GaussMode,
    "sc": SwitchableConstraintsMode,
    "mm": MaxMixtureMode,
    "dcs": DynamicCovarianceScalingMode,
    "rrr": RRRMode,
    "consensus": ConsensusMode,
}


def make_mode(name: str, dim: int, params: Mapping[str, Any] | None = None) -> RobustMode:
    """Build a mode by name; an unknown name is a clear error listing the known ones."""
    try:
        cls = MODES[name]
    except KeyError:
        raise ValueError(f"unknown robust mode {name!r}; known modes: {', '.join(sorted(MODES))}") from None
    return cls(dim, params)


__all__ = ["Decision", "LoopClosure", "RobustMode", "Selection", "State", "MODES", "make_mode"]
