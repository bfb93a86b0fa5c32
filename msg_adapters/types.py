"""Where message classes come from: rosbags' Jazzy typestore or the real rclpy packages.

The adapters build messages through a :class:`MessageTypes`, so they never import rclpy or
rosbags themselves. Both libraries name fields alike and take every field as a keyword; the
adapters always pass every field (rosbags' dataclasses have no defaults).
"""
from __future__ import annotations

import importlib
from typing import Any, Callable, Dict, Optional


class MessageTypes:
    """Resolves ROS type names (``"nav_msgs/msg/Odometry"``) to classes of one message library."""

    def __init__(self, resolve: Callable[[str], type], flavour: str, typestore: Any = None) -> None:
        self._resolve = resolve
        self._cache: Dict[str, type] = {}
        self.flavour = flavour  # "rosbags" or "rclpy"
        self.typestore = typestore  # rosbags only: serialize with typestore.serialize_cdr

    def get(self, name: str) -> type:
        cls = self._cache.get(name)
        if cls is None:
            cls = self._cache[name] = self._resolve(name)
        return cls

    def new(self, name: str, **fields: Any) -> Any:
        """A message of type ``name`` with ``fields`` (pass all of them, for rosbags)."""
        return self.get(name)(**fields)


def rosbags_types(typestore: Any = None) -> MessageTypes:
    """rosbags' dataclasses, from the Jazzy typestore unless another is given."""
    if typestore is None:
        from rosbags.typesys import Stores, get_typestore

        typestore = get_typestore(Stores.ROS2_JAZZY)
    return MessageTypes(lambda name: typestore.types[name], "rosbags", typestore)


def import_message_class(name: str) -> type:
    """``"pkg/msg/Type"`` -> ``pkg.msg.Type`` (what rosidl_runtime_py's get_message does)."""
    parts = name.split("/")
    if len(parts) == 2:  # "pkg/Type"
        parts = [parts[0], "msg", parts[1]]
    if len(parts) != 3 or not all(parts):
        raise ValueError(f"not a ROS type name: {name!r}")
    module = importlib.import_module(f"{parts[0]}.{parts[1]}")
    try:
        return getattr(module, parts[2])
    except AttributeError:
        raise ValueError(f"no message type {name!r}") from None


def rclpy_types() -> MessageTypes:
    """The real generated classes (``nav_msgs.msg.Odometry``...), imported on first use."""
    return MessageTypes(import_message_class, "rclpy")


_DEFAULT: Optional[MessageTypes] = None


def default_rosbags_types() -> MessageTypes:
    """One shared rosbags MessageTypes (building a typestore costs a few milliseconds)."""
    global _DEFAULT
    if _DEFAULT is None:
        _DEFAULT = rosbags_types()
    return _DEFAULT


def cdr_decoder(name: str, fallback: Optional[Callable[[bytes], Any]] = None) -> Callable[[bytes], Any]:
    """A function from a serialized (CDR) message of type ``name`` to a message whose fields read as
    rclpy's do; it raises AdapterError("bad_message") when the bytes are not one. rosbags' typestore
    decodes (~33 us an Odometry), else ``fallback`` (the node passes rclpy's deserialize_message,
    ~137 us, for a Jazzy install without rosbags). The node takes its edge topics raw and decodes
    them so: rclpy's own take builds a Python object per nested field (~200-500 us a message, GIL
    held, against 14 us raw), and its receive threads share the GIL with the worker."""
    from . import AdapterError

    try:
        typestore = default_rosbags_types().typestore
        decode: Callable[[bytes], Any] = lambda raw: typestore.deserialize_cdr(bytes(raw), name)
    except ImportError:
        if fallback is None:
            raise
        decode = fallback

    def checked(raw: bytes) -> Any:
        try:
            return decode(raw)
        except Exception as err:  # struct / index / unicode errors of a malformed buffer
            raise AdapterError("bad_message", f"not a {name}: {type(err).__name__}: {err}") from None
    return checked
