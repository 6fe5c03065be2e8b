"""Controller profiles: the parameter files in config/, read by ROS's own parser.

A profile is a `--params-file` for deepc_controller. `RECOMMENDED` holds every parameter: its
values are the node's built-in defaults. The others hold only what differs from it (ROS
applies a params file over the declared defaults, so either way a node started with one gets
exactly the values listed here). Files are read with rcl's YAML parser, the one
``--params-file`` uses (it reads an unquoted ``inf`` as a double where PyYAML reads a string),
through a throw-away rclpy context, and cached per process.

Profiles (config/):
- ``m545_2dof``: the product problem at 2-DOF (boom, dipper) -- recommended;
- ``m545_4dof``: the product problem at 4-DOF with the hold of telescope and shovel;
- ``m545_2dof_thesis``: the thesis's problem (6.3) at 2-DOF;
- ``m545_2dof_noisy``: the product problem at 2-DOF for noisy shovel measurements.
"""

from __future__ import annotations

import contextlib
import functools
import json
import math
import os
import sys
import tempfile
from pathlib import Path

NODE_NAME = "deepc_controller"
RECOMMENDED = "m545_2dof"
PROFILES = {
    "m545_2dof": "product problem, boom and dipper (recommended; the node's defaults)",
    "m545_4dof": "product problem, all four joints, telescope and shovel held",
    "m545_2dof_thesis": "the thesis's problem (6.3), boom and dipper",
    "m545_2dof_noisy": "product problem, boom and dipper, noisy shovel measurements",
}


def profile_for(dof: int, problem: str | None = None, noise: float = 0.0) -> str:
    """The named profile for a scenario when none is named (`problem` None = quadratic, noise
    = (5.9)'s eta): the one place deepc_demo, deepc_tune and the scenario suite choose it.
    4-DOF has one profile; the noisy one is the product problem's at 2-DOF."""
    if int(dof) == 4:
        return "m545_4dof"
    if problem == "thesis":
        return "m545_2dof_thesis"
    return "m545_2dof_noisy" if noise and noise > 0 else RECOMMENDED


class ProfileError(ValueError):
    """A profile that cannot be found or parsed (one line naming it)."""


def config_dir() -> Path:
    """The installed share/deepc_ros/config (colcon), else the source tree's config/."""
    try:
        from ament_index_python.packages import get_package_share_directory

        share = Path(get_package_share_directory("deepc_ros")) / "config"
        if share.is_dir():
            return share
    except Exception:  # not installed through colcon / no AMENT_PREFIX_PATH
        pass
    return Path(__file__).resolve().parents[1] / "config"


def profile_path(profile: str | os.PathLike) -> Path:
    """A profile name (``m545_4dof``) or a path to a params file, as a checked path."""
    text = str(profile)
    path = Path(text) if text.endswith((".yaml", ".yml")) else config_dir() / f"{text}.yaml"
    if not path.is_file():
        known = ", ".join(PROFILES)
        raise ProfileError(f"profile '{text}' not found ({path}; profiles: {known})")
    return path


@contextlib.contextmanager
def _rcl_log_held():
    """Holds what rcl writes to stderr (fd 2) inside: a refused argument logs its own
    "[ERROR] ... Failed to parse global arguments" beside the exception, which becomes the one
    error line; without an exception the held output is written after all."""
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as held:
        os.dup2(held.fileno(), 2)
        try:
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        held.seek(0)
        os.write(2, held.read())


@functools.lru_cache(maxsize=32)
def _parse(path: str, mtime: float, node: str, namespace: str) -> tuple:
    return _rcl_values(("--params-file", path), node, namespace, path)


def _rcl_values(args: tuple, node: str, namespace: str, what: str) -> tuple:
    import rclpy
    from rclpy.context import Context
    from rclpy.signals import SignalHandlerOptions

    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    ctx = Context()
    try:
        with _rcl_log_held():
            rclpy.init(
                context=ctx,
                args=["--ros-args", *args],
                signal_handler_options=SignalHandlerOptions.NO,
            )
    except Exception as exc:  # rcl's parser refuses the file (its own log line is dropped)
        raise ProfileError(f"cannot parse {what}: {' '.join(str(exc).split())}") from None
    try:
        reader = rclpy.create_node(
            node,
            namespace=namespace,
            context=ctx,
            start_parameter_services=False,
            enable_rosout=False,
        )
        values = tuple((name, p.value) for name, p in reader._parameter_overrides.items())
        reader.destroy_node()
        return values
    finally:
        rclpy.try_shutdown(context=ctx)


def read_profile(profile: str | os.PathLike, node: str = NODE_NAME, namespace: str = "/") -> dict:
    """{name: value} that rcl gives node `node` in `namespace` from the profile."""
    path = profile_path(profile)
    return dict(_parse(str(path), path.stat().st_mtime, node, namespace))


def parse_assignments(assignments, node: str = NODE_NAME) -> dict:
    """{name: value} of ``NAME=VALUE`` (or ``NAME:=VALUE``) strings, each value read by rcl
    exactly as ``--ros-args -p NAME:=VALUE`` reads it (ProfileError naming a bad one)."""
    args = []
    for text in assignments:
        name, sep, value = str(text).replace(":=", "=").partition("=")
        if not sep or not name.strip():
            raise ProfileError(f"'{text}' is not NAME=VALUE")
        args += ["-p", f"{name.strip()}:={value.strip()}"]
    if not args:
        return {}
    return dict(_rcl_values(tuple(args), node, "/", " ".join(assignments)))


def yaml_value(v) -> str:
    """A parameter value as rcl's parser reads it back with the same type (strings quoted,
    doubles with a decimal point or exponent, infinities as .inf)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return ".nan"
        if math.isinf(v):
            return ".inf" if v > 0 else "-.inf"
        text = repr(v)
        return text if any(c in text for c in ".e") else text + ".0"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(yaml_value(x) for x in v) + "]"
    if hasattr(v, "tolist"):  # numpy scalars and arrays
        return yaml_value(v.tolist())
    raise TypeError(f"cannot write {v!r} as a parameter value")


def write_profile(path: str | os.PathLike, values: dict, header: str = "") -> Path:
    """Write `values` as a deepc_controller params file (`/**/deepc_controller:` keys)."""
    lines = [f"# {line}" for line in header.splitlines()]
    lines += [f"/**/{NODE_NAME}:", "  ros__parameters:"]
    lines += [f"    {k}: {yaml_value(v)}" for k, v in values.items()]
    path = Path(path)
    path.write_text("\n".join(lines) + "\n")
    return path


def default_values() -> dict:
    """The node's built-in defaults: the recommended profile."""
    return read_profile(RECOMMENDED)


def controller_values(profile: str | os.PathLike | None = None, **overrides) -> dict:
    """Every controller parameter: the recommended profile, then `profile`, then overrides
    (names with dots may be passed as ``reference__radius=...``)."""
    values = default_values()
    if profile is not None:
        own = read_profile(profile)
        if not own:  # e.g. another node's params file: it would silently run the defaults
            raise ProfileError(
                f"profile '{profile}' sets no {NODE_NAME} parameters (keys /**/{NODE_NAME} "
                "or /**: under ros__parameters)"
            )
        values.update(own)
    values.update({k.replace("__", "."): v for k, v in overrides.items()})
    return values
