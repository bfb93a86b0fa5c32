"""The node's parameters as plain data: one list that the node declares, the params file and the
docs are written from, and the checks that turn bad values into clear errors.

No rclpy here, so tests and `config/backend.yaml` can be checked without a ROS context.
"""
from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

from ..core.graph import BackendSettings
from .keyframer import DEFAULT_SIGMAS, KeyframeSettings
from ..robust import MODES, make_mode

NODE_NAME = "backend_node"


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: its default fixes its type; ``low``/``high`` become a ROS range."""

    name: str
    default: Any
    description: str
    low: Optional[float] = None
    high: Optional[float] = None
    read_only: bool = False
    choices: Tuple[str, ...] = ()

    @property
    def is_integer(self) -> bool:
        return isinstance(self.default, int) and not isinstance(self.default, bool)

    @property
    def is_float(self) -> bool:
        return isinstance(self.default, float)

    @property
    def is_list(self) -> bool:
        return isinstance(self.default, list)


def _from_mode_modules(name: str) -> Dict[str, Any]:
    """The dicts every robust mode's module holds under ``name``, merged."""
    out: Dict[str, Any] = {}
    for cls in MODES.values():
        module = sys.modules.get(getattr(cls, "__module__", ""))
        out.update(getattr(module, name, {}) or {})
    return out


def mode_defaults() -> Dict[str, Any]:
    """Every robust mode's parameters with their defaults (each mode module's ``DEFAULTS``)."""
    return _from_mode_modules("DEFAULTS")


def _mode_descriptions() -> Dict[str, str]:
    """Each mode module's DESCRIPTIONS (a parameter without one gets a generic line)."""
    return _from_mode_modules("DESCRIPTIONS")


def node_parameters() -> List[ParamSpec]:
    """All parameters of backend_node, in the order of the params file."""
    d = BackendSettings()
    specs = [
        ParamSpec("mode", "gauss", "robust mode deciding loop closures (restart to change)",
                  read_only=True, choices=tuple(sorted(MODES))),
        ParamSpec("dim", d.dim, "2 = SE(2) graph, 3 = SE(3)", 2, 3, read_only=True),
        ParamSpec("map_frame", "map", "frame_id of path and markers"),
        ParamSpec("update_every", d.update_every,
                  "keyframes per iSAM2 update; groups are cut by keyframe count, as offline", 1, 100000,
                  read_only=True),
        ParamSpec("isam2.relinearize_threshold", d.relinearize_threshold, "iSAM2 relinearization threshold",
                  0.0, 100.0, read_only=True),
        ParamSpec("isam2.relinearize_skip", d.relinearize_skip, "iSAM2 relinearize every N updates", 1, 1000,
                  read_only=True),
        ParamSpec("isam2.extra_iterations", d.extra_iterations,
                  "extra iSAM2 iterations after an update that added or removed loop closures", 0, 100,
                  read_only=True),
        ParamSpec("isam2.final_relinearizations", d.final_relinearizations,
                  "at most this many full relinearisations (batch Gauss-Newton steps over the whole graph) "
                  "when the queue is flushed (end of stream, idle) and the graph changed: iSAM2's threshold "
                  "leaves the robust modes' many small moves unconverged (0 = off)", 0, 1000, read_only=True),
        ParamSpec("isam2.final_tolerance", d.final_tolerance,
                  "m; the final relinearisations stop when no keyframe moved more than this in a pass",
                  0.0, 100.0, read_only=True),
        ParamSpec("isam2.final_error_tolerance", d.final_error_tolerance,
                  "... or when the objective changed by less than this share of itself in a pass",
                  0.0, 1.0, read_only=True),
        ParamSpec("isam2.final_restart", d.final_restart,
                  "after the final relinearisations, solve the graph again from the odometry guess (as a batch "
                  "solver starts) and keep the solution of lower objective (costs a second solve per flush)",
                  read_only=True),
        ParamSpec("qos_depth", 0, "history of the two input subscriptions: 0 = keep all (a burst loses nothing: "
                  "the writer waits), N = keep-last N (the decision topics keep-last this, 10000 when 0)", 0, 1000000,
                  read_only=True),
        ParamSpec("publish_period", 0.5, "s; minimum time between path/markers messages (0 = every update; "
                  "always published after an idle flush)", 0.0, 3600.0),
        ParamSpec("flush_timeout", 1.0, "s; when no edge arrived for this long, fold whatever is queued "
                  "(bounds the latency at the end of a stream)", 0.01, 3600.0),
        ParamSpec("reorder_window", 0.2, "s; how long a complete group waits for loop closures still in "
                  "flight on the other topic (unless a later loop closure already arrived; time spent in updates "
                  "does not count)", 0.0, 60.0),
        ParamSpec("hold_timeout", 10.0, "s; how long a loop closure naming a keyframe not created yet waits "
                  "for odometry: it is refused as future_keyframe once odometry continues from a keyframe stamped "
                  "after it, or once no odometry edge arrived for this long since it came; odometry from a keyframe "
                  "not created yet waits as long (time spent in updates does not count)", 0.0, 3600.0),
        ParamSpec("max_held", 100000, "edges held at most while they wait for a keyframe (loop closures and "
                  "odometry from a keyframe not created yet); beyond it the oldest is refused as hold_overflow",
                  1, 100000000, read_only=True),
        ParamSpec("gap_sigma", 0.0, "m and rad; when odometry stays stalled behind a lost message for "
                  "hold_timeout, the chain's head is joined to where odometry goes on by a step the map does not know "
                  "(one odometry_gap warning; loop closures across it place what follows). Above 0: also the guess "
                  "that the robot moved one step there, as a loop closure of this sigma the robust mode decides "
                  "(gauss takes it even where the robot was carried)", 0.0, 1e6, read_only=True),
        ParamSpec("odometry_stamp_jump", 60.0, "s; odometry from the chain's head stamped further after it waits "
                  "hold_timeout before it goes in (it may be a dead end: refused as not_chain if the chain goes on "
                  "without it)", 0.0, 1e9, read_only=True),
        ParamSpec("diagnostics_period", 1.0, "s; period of the diagnostics message", 0.01, 3600.0),
        ParamSpec("output_dir", "", "directory ~/save writes to ('' = $ROS_HOME/robust_backend, "
                  "default ~/.ros/robust_backend)"),
        ParamSpec("persist_path", "", "file (JSON, graph g2o beside it) the node keeps its graph and decisions in, "
                  "written atomically every persist_period and on shutdown ('' = off)", read_only=True),
        ParamSpec("persist_period", 5.0, "s; how often the graph is persisted while it changes", 0.05, 86400.0),
        ParamSpec("initial_graph", "", "start from this persisted graph (a persist_path file; a missing file "
                  "means start empty) ('' = start empty)", read_only=True),
        ParamSpec("markers.line_width", 0.05, "m; width of the loop-closure lines", 0.0, 100.0),
        ParamSpec("keyframe.distance", 1.0, "m; from the odom input, a keyframe when the robot moved this far "
                  "since the last one", 1e-6, 1e6, read_only=True),
        ParamSpec("keyframe.angle", 0.5, "rad; ... or turned this much", 1e-6, 1e6, read_only=True),
        ParamSpec("keyframe.period", 0.0, "s; ... or this long passed (0 = off)", 0.0, 1e6, read_only=True),
        ParamSpec("keyframe.odometry_sigmas", list(DEFAULT_SIGMAS), "m, m, m, rad, rad, rad (x, y, z, rot x, rot y, "
                  "rot z); sigmas of an odometry edge the node makes when the odom messages' covariance does not grow "
                  "between the two keyframes (2D reads x, y, rot z)", 1e-9, 1e6, read_only=True),
        ParamSpec("keyframe.history", 100000, "odom messages kept to look up the pose at a loop closure's stamp",
                  2, 100000000, read_only=True),
        ParamSpec("keyframe.stamp_wait", 5.0, "s; a loop closure naming a time odometry has not reached waits while "
                  "odometry arrives, and is refused as stamp_too_new once none arrived for this long (at most 10x this "
                  "in all); one naming a time after the newest keyframe waits, by the odometry's clock, until a keyframe "
                  "at or after it is made or the odometry has gone on past it longer than the newest keyframe lies "
                  "before it (then the newest; the newest too once odometry is silent this long)", 0.0, 3600.0, read_only=True),
        ParamSpec("keyframe.max_waiting", 10000, "loop closures by stamp waiting at most; beyond it the oldest is "
                  "refused as stamp_wait_overflow", 1, 100000000, read_only=True),
        ParamSpec("publish_tf", True, "broadcast map_frame -> the odom frame on /tf with every pose (needs tf2_msgs "
                  "importable; else one info line and off)", read_only=True),
    ]
    described = _mode_descriptions()
    for name, default in mode_defaults().items():
        text = described.get(name, f"parameter of robust mode '{name.split('.')[0]}' (see robust/{name.split('.')[0]}.py)")
        specs.append(ParamSpec(name, default, text, read_only=True))
    return specs


def check(specs: Sequence[ParamSpec], values: Mapping[str, Any]) -> None:
    """ValueError with a readable message for a value no spec allows (types are rclpy's job)."""
    by_name = {s.name: s for s in specs}
    for name, value in values.items():
        spec = by_name.get(name)
        if spec is None:
            continue
        if spec.choices and value not in spec.choices:
            raise ValueError(f"parameter {name}: must be one of {', '.join(spec.choices)}, got {value!r}")
        if spec.is_list and len(list(value)) != len(spec.default):
            raise ValueError(f"parameter {name}: must have {len(spec.default)} values, got {list(value)!r}")
        if (spec.is_float or spec.is_integer or spec.is_list) and not isinstance(value, bool):
            for x in (list(value) if spec.is_list else [value]):
                x = float(x)
                if not math.isfinite(x):
                    raise ValueError(f"parameter {name}: must be finite, got {value!r}")
                if spec.low is not None and x < spec.low or spec.high is not None and x > spec.high:
                    raise ValueError(f"parameter {name}: must be within [{spec.low}, {spec.high}], got {value!r}")


def backend_settings(values: Mapping[str, Any]) -> BackendSettings:
    return BackendSettings(dim=int(values["dim"]), update_every=int(values["update_every"]),
                           relinearize_threshold=float(values["isam2.relinearize_threshold"]),
                           relinearize_skip=int(values["isam2.relinearize_skip"]),
                           extra_iterations=int(values["isam2.extra_iterations"]),
                           final_relinearizations=int(values.get("isam2.final_relinearizations",
                                                                 BackendSettings.final_relinearizations)),
                           final_tolerance=float(values.get("isam2.final_tolerance", BackendSettings.final_tolerance)),
                           final_error_tolerance=float(values.get("isam2.final_error_tolerance",
                                                                  BackendSettings.final_error_tolerance)),
                           final_restart=bool(values.get("isam2.final_restart", BackendSettings.final_restart)))


def keyframe_settings(values: Mapping[str, Any]) -> KeyframeSettings:
    """The keyframer's settings (the odom input)."""
    return KeyframeSettings(distance=float(values["keyframe.distance"]), angle=float(values["keyframe.angle"]),
                            period=float(values["keyframe.period"]),
                            odometry_sigmas=tuple(float(x) for x in values["keyframe.odometry_sigmas"]),
                            history=int(values["keyframe.history"]))


def mode_params(values: Mapping[str, Any]) -> Dict[str, Any]:
    """The robust-mode parameters (every mode reads only its own prefix)."""
    names = set(mode_defaults())
    return {k: v for k, v in values.items() if k in names}


def build_mode(values: Mapping[str, Any]):
    """The robust mode the values ask for; ValueError (the mode's own message) when they are bad."""
    return make_mode(str(values["mode"]), int(values["dim"]), mode_params(values))


# ----------------------------------------------------------------- text
def _yaml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        text = repr(value)
        if "e" in text and "." not in text.split("e")[0]:  # 1e-12 -> 1.0e-12 (YAML 1.1 float)
            mantissa, exponent = text.split("e")
            text = f"{mantissa}.0e{exponent}"
        return text
    if isinstance(value, int):
        return str(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_yaml_value(v) for v in value) + "]"
    return '"' + str(value).replace('"', '\\"') + '"'


def _range_text(spec: ParamSpec) -> str:
    if spec.choices:
        return " | ".join(spec.choices)
    if spec.low is not None:
        kind = type(spec.default[0]) if spec.is_list else type(spec.default)
        return f"[{_yaml_value(kind(spec.low))}, {_yaml_value(kind(spec.high))}]" + (" each" if spec.is_list else "")
    return ""


def yaml_text(specs: Sequence[ParamSpec], node_name: str = NODE_NAME) -> str:
    """The params file: nested by the dots of the names, a comment per parameter."""
    lines = ["# backend_node parameters, with their defaults (generated from robust_backend/live/parameters.py).",
             "#   backend_node --ros-args --params-file config/backend.yaml [-p mode:=sc]",
             f"# Applies to a node named {node_name} in any namespace; for a renamed node use '/**:'.",
             "# [ro] = read-only: set it at startup (file or -p), a change needs a restart.",
             f"/**/{node_name}:", "  ros__parameters:"]
    groups: Dict[str, List[ParamSpec]] = {}
    for spec in specs:
        head = spec.name.split(".")[0] if "." in spec.name else ""
        groups.setdefault(head, []).append(spec)
    for head, members in groups.items():
        indent = "    "
        if head:
            lines.append(f"    {head}:")
            indent = "      "
        for spec in members:
            key = spec.name.split(".", 1)[1] if head else spec.name
            note = ("[ro] " if spec.read_only else "") + spec.description
            rng = _range_text(spec)
            if rng:
                note += f"; {rng}"
            lines.append(f"{indent}# {note}")
            lines.append(f"{indent}{key}: {_yaml_value(spec.default)}")
    return "\n".join(lines) + "\n"


def markdown_table(specs: Sequence[ParamSpec]) -> str:
    """The parameters as a Markdown table (``|`` inside a cell escaped)."""
    def cell(text: str) -> str:
        return text.replace("|", "\\|")

    rows = ["| parameter | default | range | runtime | description |", "|---|---|---|---|---|"]
    for s in specs:
        rows.append(f"| `{s.name}` | `{cell(_yaml_value(s.default))}` | {cell(_range_text(s))} | "
                    f"{'no (restart)' if s.read_only else 'yes'} | {cell(s.description)} |")
    return "\n".join(rows) + "\n"


#: The table's markers in docs/parameters.md (the flag rewrites them in any Markdown file that has them).
README_BEGIN = "<!-- parameters: generated by `python -m robust_backend.live.parameters --readme docs/parameters.md` -->"
README_END = "<!-- end of parameters -->"


def readme_with_table(text: str, specs: Sequence[ParamSpec]) -> str:
    """``text`` (a Markdown page, docs/parameters.md) with the block between the parameter markers
    replaced by the table."""
    head, sep, rest = text.partition(README_BEGIN)
    _, sep2, tail = rest.partition(README_END)
    if not sep or not sep2:
        raise ValueError("the file has no parameter markers")
    return f"{head}{README_BEGIN}\n{markdown_table(specs)}{README_END}{tail}"


def main(argv: Optional[List[str]] = None) -> int:
    """`python -m robust_backend.live.parameters [--yaml FILE] [--markdown] [--readme FILE]`: regenerate the
    params file (after adding a mode), print the docs table or rewrite it in docs/parameters.md."""
    import argparse

    ap = argparse.ArgumentParser(prog="python -m robust_backend.live.parameters", description=main.__doc__)
    ap.add_argument("--yaml", help="write the params file here (e.g. config/backend.yaml)")
    ap.add_argument("--markdown", action="store_true", help="print the parameters table")
    ap.add_argument("--readme", help="rewrite the parameters table between the markers of this Markdown file in place "
                    "(docs/parameters.md)")
    args = ap.parse_args(argv)
    specs = node_parameters()
    if args.readme:
        with open(args.readme) as fh:
            text = readme_with_table(fh.read(), specs)
        with open(args.readme, "w") as fh:
            fh.write(text)
    if args.yaml:
        with open(args.yaml, "w") as fh:
            fh.write(yaml_text(specs))
    if args.markdown:
        print(markdown_table(specs), end="")
    if not args.yaml and not args.markdown and not args.readme:
        print(yaml_text(specs), end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
