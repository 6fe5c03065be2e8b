"""Channel names and units shared by every part of the package (one place for them)."""

from __future__ import annotations

#: Arm joints of the M545 in the order used by every array in this package (contract).
JOINT_NAMES: tuple[str, ...] = ("boom", "dipper", "telescope", "shovel")
#: Units of the joint positions; velocities are the same per second.
JOINT_UNITS: dict[str, str] = {"boom": "rad", "dipper": "rad", "telescope": "m", "shovel": "rad"}
#: Joint ranges of the M545 arm (docs/design.md section 10; telescope stroke in m, others in rad).
JOINT_LIMITS: dict[str, tuple[float, float]] = {
    "boom": (-0.1, 1.28),
    "dipper": (-1.1, 1.0),
    "telescope": (0.0, 1.77),
    "shovel": (-2.3, 0.64),
}
#: Largest joint velocity the M545's valves deliver (rad/s; telescope m/s): the bound of every
#: velocity limit a controller may be given.
JOINT_VELOCITY_LIMITS: dict[str, float] = {
    "boom": 0.6,
    "dipper": 0.8,
    "telescope": 0.5,
    "shovel": 1.0,
}
#: Shovel contact point coordinates in the cabin frame (x forward, z up).
POINT_NAMES: tuple[str, ...] = ("x", "z")
POINT_UNITS: dict[str, str] = {"x": "m", "z": "m"}
#: Joints that move in 2-DOF mode (telescope and shovel frozen).
ACTIVE_JOINTS: dict[int, tuple[str, ...]] = {2: ("boom", "dipper"), 4: JOINT_NAMES}


def joint_indices(names) -> list[int]:
    """Indices into JOINT_NAMES of `names`; ValueError naming an unknown joint."""
    out = []
    for name in names:
        if name not in JOINT_NAMES:
            raise ValueError(f"unknown joint '{name}' (known: {', '.join(JOINT_NAMES)})")
        out.append(JOINT_NAMES.index(name))
    return out


def unit_of(name: str, rate: bool = False) -> str:
    """Unit of a channel ('x', 'z' or a joint name); `rate` gives the per-second unit."""
    if name in POINT_UNITS:
        base = POINT_UNITS[name]
    elif name in JOINT_UNITS:
        base = JOINT_UNITS[name]
    else:
        raise ValueError(f"unknown channel '{name}'")
    return f"{base}/s" if rate else base
