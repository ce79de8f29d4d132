"""The machine in 3D, for Foxglove: the boom, the arm and the bucket as the linkage puts them.

Frames (Foxglove's convention, z up; the machine works in the x-z plane, y = 0, x forward as in
machines/*.toml): `world` -> `boom` (at the boom foot, turned by theta1 about -y) -> `arm` (at the
boom/arm pin, theta2) -> `bucket` (at the arm/bucket pin, theta3), from the plant's true joint angles
(plant/state.joint_angle). The same chain under `reference/` from the gateway's reference cylinder
positions (gateway/joints.reference, through the linkage's inverse kinematics): the pose the controller
is asked to reach, drawn as a ghost. The cylinders are lines between their pins, in `world`.

`Scene.frame()` gives one foxglove.FrameTransforms and one foxglove.SceneUpdate (every entity, so a
viewer that joins late has the whole machine from its first frame).
"""

from __future__ import annotations

import math

import numpy as np


def _rot(a: float, x: float, z: float) -> tuple[float, float]:
    c, s = math.cos(a), math.sin(a)
    return c * x - s * z, s * x + c * z


class Scene:
    def __init__(self, geometry, telemetry_machine: str = "bench"):
        from exhil_lib.linkage import Linkage
        self.g = geometry
        self.linkage = Linkage(geometry)
        self.name = telemetry_machine

    @classmethod
    def for_machine(cls, machine_name: str | None, telemetry_machine: str = "bench") -> "Scene":
        from exhil_lib.machine import load_machine
        return cls(load_machine(machine_name).linkage_geometry, telemetry_machine)

    # ---------------------------------------------------------------- geometry
    def pins(self, theta) -> dict:
        """World (x, z) of the joints, the tip and each cylinder's two pins, for joint angles theta."""
        from exhil_lib.linkage import bucket_rocker_pin
        g = self.g
        t1, t2, t3 = (float(v) for v in theta)
        a1, a2, a3 = t1, t1 + t2, t1 + t2 + t3
        fx, fz = g.foot_x, g.foot_z
        p2 = (fx + g.boom_length * math.cos(a1), fz + g.boom_length * math.sin(a1))
        p3 = (p2[0] + g.arm_length * math.cos(a2), p2[1] + g.arm_length * math.sin(a2))
        tip = (p3[0] + g.bucket_length * math.cos(a3), p3[1] + g.bucket_length * math.sin(a3))

        def in_frame(origin, a, x, z):
            dx, dz = _rot(a, x, z)
            return origin[0] + dx, origin[1] + dz
        foot = (fx, fz)
        hx, hz = bucket_rocker_pin(g, t3)
        return {"foot": foot, "arm_pin": p2, "bucket_pin": p3, "tip": tip,
                "boom_cylinder": ((fx + g.boom_base_x, fz + g.boom_base_z), in_frame(foot, a1, g.boom_rod_x, g.boom_rod_z)),
                "arm_cylinder": (in_frame(foot, a1, g.arm_base_x, g.arm_base_z), in_frame(p2, a2, g.arm_rod_x, g.arm_rod_z)),
                "bucket_cylinder": (in_frame(p2, a2, g.bucket_base_x, g.bucket_base_z), in_frame(p2, a2, hx, hz))}

    # ---------------------------------------------------------------- messages
    def frame(self, theta, reference_positions, log_ns: int):
        from foxglove.messages import (Color, CubePrimitive, FrameTransform, FrameTransforms, LinePrimitive,
                                       LinePrimitiveLineType, Point3, Pose, Quaternion, SceneEntity, SceneUpdate,
                                       Timestamp, Vector3)
        ts = Timestamp(sec=log_ns // 1_000_000_000, nsec=log_ns % 1_000_000_000)
        g = self.g
        ref = None
        if reference_positions is not None:
            try:
                ref = self.linkage.joint_angles(np.asarray(reference_positions, dtype=float))
            except Exception:  # noqa: BLE001 - a reference outside the linkage's range: no ghost
                ref = None

        def chain(prefix: str, th) -> list:
            t1, t2, t3 = (float(v) for v in th)

            def tf(parent, child, x, z, angle):
                return FrameTransform(timestamp=ts, parent_frame_id=parent, child_frame_id=child,
                                      translation=Vector3(x=x, y=0.0, z=z),
                                      rotation=Quaternion(x=0.0, y=-math.sin(angle / 2), z=0.0, w=math.cos(angle / 2)))
            return [tf("world", f"{prefix}boom", g.foot_x, g.foot_z, t1),
                    tf(f"{prefix}boom", f"{prefix}arm", g.boom_length, 0.0, t2),
                    tf(f"{prefix}arm", f"{prefix}bucket", g.arm_length, 0.0, t3)]

        transforms = chain("", theta) + (chain("reference/", ref) if ref is not None else [])

        def pose(x=0.0, y=0.0, z=0.0):
            return Pose(position=Vector3(x=x, y=y, z=z), orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))

        def link(frame, length, width, height, color, eid):
            return SceneEntity(timestamp=ts, frame_id=frame, id=eid, frame_locked=True,
                               cubes=[CubePrimitive(pose=pose(length / 2), size=Vector3(x=length, y=width, z=height),
                                                    color=color)])
        yellow = Color(r=0.96, g=0.70, b=0.10, a=1.0)
        ghost = Color(r=0.20, g=0.80, b=0.35, a=0.30)
        entities = [
            SceneEntity(timestamp=ts, frame_id="world", id="base", frame_locked=True,
                        cubes=[CubePrimitive(pose=pose(-0.35, 0.0, 0.22), size=Vector3(x=1.9, y=1.3, z=0.44),
                                             color=Color(r=0.25, g=0.25, b=0.27, a=1.0)),
                               CubePrimitive(pose=pose(-0.45, 0.0, 0.9), size=Vector3(x=1.1, y=1.0, z=0.9),
                                             color=Color(r=0.85, g=0.62, b=0.12, a=1.0))]),
            link("boom", g.boom_length, 0.14, 0.18, yellow, "boom"),
            link("arm", g.arm_length, 0.11, 0.14, yellow, "arm"),
            link("bucket", g.bucket_length, 0.45, 0.08, Color(r=0.35, g=0.35, b=0.38, a=1.0), "bucket"),
        ]
        pins = self.pins(theta)
        points = []
        for name in ("boom_cylinder", "arm_cylinder", "bucket_cylinder"):
            (x0, z0), (x1, z1) = pins[name]
            points += [Point3(x=x0, y=0.0, z=z0), Point3(x=x1, y=0.0, z=z1)]
        entities.append(SceneEntity(timestamp=ts, frame_id="world", id="cylinders", frame_locked=True,
                                    lines=[LinePrimitive(type=LinePrimitiveLineType.LineList, pose=pose(),
                                                         thickness=0.06, scale_invariant=False, points=points,
                                                         color=Color(r=0.55, g=0.60, b=0.70, a=1.0))]))
        if ref is not None:
            entities += [link("reference/boom", g.boom_length, 0.15, 0.19, ghost, "reference/boom"),
                         link("reference/arm", g.arm_length, 0.12, 0.15, ghost, "reference/arm"),
                         link("reference/bucket", g.bucket_length, 0.46, 0.09, ghost, "reference/bucket")]
        return FrameTransforms(transforms=transforms), SceneUpdate(entities=entities)
