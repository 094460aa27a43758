"""Bodies built from primitives: free objects and articulated ones (drawers, taps, buttons).

pybullet_data ships no drawer, tap, jar, bulb, grill or button, so every task object is made
here from boxes, cylinders and spheres. A body is one base part plus links; each link is one
coloured part (PyBullet colours whole links, not single shapes), joined to its parent by a
fixed, prismatic or revolute joint. Movable joints are held by a small velocity-control force
(as CALVIN does), so they stay where the robot leaves them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import pybullet as p

from sim.geometry import quat_yaw

# RLBench's colour list (name, rgb), in its order.
COLORS: dict[str, tuple[float, float, float]] = {
    "red": (1.0, 0.0, 0.0),
    "maroon": (0.5, 0.0, 0.0),
    "lime": (0.0, 1.0, 0.0),
    "green": (0.0, 0.5, 0.0),
    "blue": (0.0, 0.0, 1.0),
    "navy": (0.0, 0.0, 0.5),
    "yellow": (1.0, 1.0, 0.0),
    "cyan": (0.0, 1.0, 1.0),
    "magenta": (1.0, 0.0, 1.0),
    "silver": (0.75, 0.75, 0.75),
    "gray": (0.5, 0.5, 0.5),
    "orange": (1.0, 0.5, 0.0),
    "olive": (0.5, 0.5, 0.0),
    "purple": (0.5, 0.0, 0.5),
    "teal": (0.0, 0.5, 0.5),
    "azure": (0.0, 0.5, 1.0),
    "violet": (0.5, 0.0, 1.0),
    "rose": (1.0, 0.0, 0.5),
    "black": (0.0, 0.0, 0.0),
    "white": (1.0, 1.0, 1.0),
}
COLOR_NAMES = tuple(COLORS)


def rgba(name_or_rgb, alpha: float = 1.0) -> tuple[float, float, float, float]:
    rgb = COLORS[name_or_rgb] if isinstance(name_or_rgb, str) else name_or_rgb
    return (float(rgb[0]), float(rgb[1]), float(rgb[2]), alpha)


@dataclass(frozen=True)
class Part:
    """One primitive. `size`: box half extents (3,), cylinder (radius, height), sphere (radius,)."""

    shape: str
    size: tuple[float, ...]
    color: tuple[float, float, float, float] = (0.6, 0.6, 0.6, 1.0)
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)  # geometry position in its link frame
    orientation: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)
    collide: bool = True


@dataclass(frozen=True)
class Link:
    """A part joined to its parent (-1 = the base, else an index into the links list)."""

    part: Part
    mass: float = 0.05
    parent: int = -1
    joint: str = "fixed"  # fixed | prismatic | revolute
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)  # joint position in the parent frame
    limits: tuple[float, float] | None = None
    friction: float = 1.0  # the holding force (N or N m) of a movable joint
    name: str = ""


_JOINT_TYPES = {"fixed": p.JOINT_FIXED, "prismatic": p.JOINT_PRISMATIC, "revolute": p.JOINT_REVOLUTE}


def _shapes(client: int, part: Part) -> tuple[int, int]:
    kwargs: dict = {}
    if part.shape == "box":
        geom, kwargs["halfExtents"] = p.GEOM_BOX, list(part.size)
    elif part.shape == "cylinder":
        geom, kwargs["radius"], kwargs["length"] = p.GEOM_CYLINDER, part.size[0], part.size[1]
    elif part.shape == "sphere":
        geom, kwargs["radius"] = p.GEOM_SPHERE, part.size[0]
    else:
        raise ValueError(f"unknown shape {part.shape!r}")
    collision = -1
    if part.collide:
        # PyBullet names a cylinder's length `height` for collision shapes, `length` for visual ones.
        collision_kwargs = {("height" if k == "length" else k): v for k, v in kwargs.items()}
        collision = p.createCollisionShape(
            geom,
            collisionFramePosition=part.offset,
            collisionFrameOrientation=part.orientation,
            physicsClientId=client,
            **collision_kwargs,
        )
    visual = p.createVisualShape(
        geom,
        rgbaColor=part.color,
        visualFramePosition=part.offset,
        visualFrameOrientation=part.orientation,
        physicsClientId=client,
        **kwargs,
    )
    return collision, visual


_LINK_NAMES: dict[tuple[int, int], tuple[str, ...]] = {}  # (client, body) -> its links' names ("" unnamed)


def link_name(client: int, body: int, link: int) -> str:
    """The name a task gave link `link` of `body` ("" if none, or for the base)."""
    names = _LINK_NAMES.get((client, body), ())
    return names[link] if 0 <= link < len(names) else ""


def make_body(
    client: int,
    base: Part,
    position,
    yaw: float = 0.0,
    base_mass: float = 0.0,
    links: Sequence[Link] = (),
    lateral_friction: float = 1.0,
) -> int:
    """Create a body; `base_mass` 0 makes the base static (links may still move)."""
    base_collision, base_visual = _shapes(client, base)
    link_shapes = [_shapes(client, link.part) for link in links]
    body = p.createMultiBody(
        baseMass=base_mass,
        baseCollisionShapeIndex=base_collision,
        baseVisualShapeIndex=base_visual,
        basePosition=list(position),
        baseOrientation=list(quat_yaw(yaw)),
        linkMasses=[link.mass for link in links],
        linkCollisionShapeIndices=[s[0] for s in link_shapes],
        linkVisualShapeIndices=[s[1] for s in link_shapes],
        linkPositions=[list(link.origin) for link in links],
        linkOrientations=[[0, 0, 0, 1] for _ in links],
        linkInertialFramePositions=[[0, 0, 0] for _ in links],
        linkInertialFrameOrientations=[[0, 0, 0, 1] for _ in links],
        linkParentIndices=[link.parent + 1 for link in links],  # PyBullet: 0 is the base
        linkJointTypes=[_JOINT_TYPES[link.joint] for link in links],
        linkJointAxis=[list(link.axis) for link in links],
        physicsClientId=client,
    )
    _LINK_NAMES[(client, body)] = tuple(link.name for link in links)
    p.changeDynamics(body, -1, lateralFriction=lateral_friction, physicsClientId=client)
    for index, link in enumerate(links):
        p.changeDynamics(body, index, lateralFriction=lateral_friction, physicsClientId=client)
        if link.joint == "fixed":
            continue
        if link.limits is not None:
            p.changeDynamics(
                body,
                index,
                jointLowerLimit=link.limits[0],
                jointUpperLimit=link.limits[1],
                physicsClientId=client,
            )
        p.setJointMotorControl2(
            body, index, p.VELOCITY_CONTROL, targetVelocity=0.0, force=link.friction, physicsClientId=client
        )
    return body


def box(
    client: int,
    half_extents,
    position,
    color,
    yaw: float = 0.0,
    mass: float = 0.1,
    lateral_friction: float = 1.0,
) -> int:
    return make_body(
        client,
        Part("box", tuple(half_extents), rgba(color)),
        position,
        yaw,
        mass,
        lateral_friction=lateral_friction,
    )


def cylinder(
    client: int, radius: float, height: float, position, color, yaw: float = 0.0, mass: float = 0.1
) -> int:
    return make_body(client, Part("cylinder", (radius, height), rgba(color)), position, yaw, mass)


def joint_position(client: int, body: int, joint: int) -> float:
    return float(p.getJointState(body, joint, physicsClientId=client)[0])


def base_pose(client: int, body: int) -> tuple[np.ndarray, np.ndarray]:
    position, orientation = p.getBasePositionAndOrientation(body, physicsClientId=client)
    return np.asarray(position), np.asarray(orientation)


def link_pose(client: int, body: int, link: int) -> tuple[np.ndarray, np.ndarray]:
    """World pose of a link's frame (the base when link is -1)."""
    if link < 0:
        return base_pose(client, body)
    state = p.getLinkState(body, link, computeForwardKinematics=True, physicsClientId=client)
    return np.asarray(state[4]), np.asarray(state[5])


@dataclass
class Placement:
    """Rejection sampling of object positions in a rectangle with a minimum spacing."""

    low: tuple[float, float]
    high: tuple[float, float]
    taken: list[tuple[np.ndarray, float]] = field(default_factory=list)

    def sample(self, rng: np.random.Generator, radius: float, tries: int = 200) -> np.ndarray:
        for _ in range(tries):
            xy = rng.uniform(self.low, self.high)
            if all(np.linalg.norm(xy - other) >= radius + other_radius for other, other_radius in self.taken):
                self.taken.append((xy, radius))
                return xy
        raise RuntimeError("could not place an object without overlap; enlarge the area")

    def sample_many(
        self, rng: np.random.Generator, radii, tries: int = 200, restarts: int = 50
    ) -> list[np.ndarray]:
        """One position per radius. Placed one after another, the first few can leave no room for
        the next: then the whole set starts again (a set placed at the first attempt draws exactly
        what `sample` one by one would, so only layouts that used to fail change)."""
        kept = list(self.taken)
        for _ in range(restarts):
            try:
                return [self.sample(rng, radius, tries) for radius in radii]
            except RuntimeError:
                self.taken = list(kept)
        raise RuntimeError("could not place the objects without overlap; enlarge the area")
