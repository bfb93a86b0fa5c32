"""ROS message <-> core types, by attribute access only.

The same functions take rclpy messages and rosbags' Jazzy dataclasses, so the node, the bag
tools and the tests share one encoding. This package imports nothing heavy: pick a submodule
(``msg_adapters.edges``, ``msg_adapters.types``) and it imports what it needs.
"""
from __future__ import annotations


class AdapterError(ValueError):
    """A message that cannot become a core value; ``reason`` is a short counter name."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


__all__ = ["AdapterError"]
