"""The pick-and-place world of LaRA-VLA-small: a MuJoCo table top as a gymnasium env, its camera, a scripted expert.

A Cartesian gripper (three slide joints under PD servos, two coupled slide fingers that grasp by contact and friction
alone, no weld) moves coloured cubes and cylinders into bowls, plates and baskets. Suites: `single` (one object into
one container) and `long` (two named objects into one container, one after the other), toy versions of the paper's
LIBERO and long-horizon real-robot tasks. Every episode also holds 1-2 distractor objects and a distractor container,
so the instruction must be read and grounded. The scripted expert records the demonstrations that data.py annotates.

Frame: the camera stands in front of the table at -y, looking toward +y and tilted down. World +x = image right,
+y = away from the camera ("forward", image up), +z = up. The table surface is z = TABLE_Z = 0.

    python sim.py --check-expert                # expert success on 100 single and 50 long seeded episodes
    python sim.py --bench                       # env steps/s including the 64x64 render, pinned to one core
    python sim.py --save-image x.png --seed 0   # look at a first frame at 256x256
"""
import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless by default; must be set before mujoco is imported

import argparse
import dataclasses
import math
import platform
import struct
import sys
import time
import zlib

import gymnasium as gym
import mujoco
import numpy as np

TABLE_Z = 0.0
MAX_DELTA = 0.02                    # metres per step for an action component of 1
TIMESTEP, N_SUBSTEPS = 0.004, 5     # one env step = 20 ms of physics (50 Hz control)
EE_LOW = np.array([-0.2, -0.17, 0.022])    # limits of the end effector (the grasp point, 2 cm above the fingertips)
EE_HIGH = np.array([0.2, 0.17, 0.25])
TABLE_XY = np.array([0.21, 0.19])   # every object and container lies inside |x| < 0.21, |y| < 0.19: all in view
FINGER_OPEN = 0.036                 # half-gap of the open fingers: object half-width + 1.1 cm of clearance
FINGER_SPEED = FINGER_OPEN / 3      # the fingers close in about 3 steps, so "closing" is visible in the data
HALF = 0.025                        # objects are 5 cm cubes and 5 cm x 5 cm cylinders: 6+ px wide at 64x64
FINGER_PAD = 0.01                   # half-width of a finger pad along y (EXPERIMENTS.md, fourth round, measures 0.015)
RGB = {"red": (0.85, 0.12, 0.1), "green": (0.1, 0.65, 0.15), "blue": (0.12, 0.25, 0.9),
       "yellow": (0.95, 0.8, 0.05), "white": (0.92, 0.92, 0.92)}
OBJECT_COLOURS, SHAPES = ("red", "green", "blue", "yellow"), ("cube", "cylinder")
CONTAINER_COLOURS, KINDS = ("blue", "red", "white"), ("bowl", "plate", "basket")
BASE_TOP = {"bowl": 0.006, "plate": 0.008, "basket": 0.006}   # height of the surface an object rests on
PLACE_Z = 0.007 + HALF                # a placed object's centre above its container's origin (BASE_TOP's mean)
INNER = {"bowl": 0.07, "plate": 0.075, "basket": 0.068}       # inner radius (basket: inner half-width)
WALL_H = 0.035
HOLDOUT = (("red", "cube", "bowl"), ("green", "cylinder", "plate"),   # a suggested generalisation split
           ("blue", "cube", "basket"), ("yellow", "cylinder", "bowl"))
SINGLE_PHRASES = ("put the {o} {in} the {c}", "place the {o} {into} the {c}", "move the {o} {into} the {c}",
                  "pick up the {o} and put it {in} the {c}")
LONG_PHRASES = ("put the {o} and then the {o2} {in} the {c}", "place the {o} {into} the {c}, then the {o2}",
                "move the {o} and then the {o2} {into} the {c}",
                "put the {o} {in} the {c} and then put the {o2} {in} the {c}")
MAX_STEPS = {"single": 120, "long": 240}
LAYOUT_VERSION = 2     # 2: each kind of role laid out in random order (1: the targets first); saved with every result


# ---------------------------------------------------------------- the MJCF, built here so the world is one file
def _rgba(colour):
    return f'rgba="{" ".join(map(str, RGB[colour]))} 1"'


def _object_xml(colour, shape):
    size = f'type="box" size="{HALF} {HALF} {HALF}"' if shape == "cube" else f'type="cylinder" size="{HALF} {HALF}"'
    return f'<body name="{colour}_{shape}"><freejoint/><geom class="obj" {size} {_rgba(colour)}/></body>'


def _container_xml(colour, kind):
    """Containers are mocap bodies (placed per episode, never pushed). Concave shapes are built of convex pieces."""
    rgba, r, t, h = _rgba(colour), INNER[kind] + 0.004, 0.004, WALL_H / 2
    if kind == "plate":
        geoms = [f'<geom type="cylinder" size="0.082 0.004" pos="0 0 0.004" {rgba}/>']
    elif kind == "bowl":        # a round base and a ring of 16 wall segments
        geoms = [f'<geom type="cylinder" size="{r} 0.003" pos="0 0 0.003" {rgba}/>'] + [
            f'<geom type="box" size="{t} {r * 0.21:.4f} {h}" pos="{r * np.cos(a):.4f} {r * np.sin(a):.4f} {h}" '
            f'euler="0 0 {a:.4f}" {rgba}/>' for a in np.linspace(0, 2 * np.pi, 16, endpoint=False)]
    else:                       # basket: a square base and four walls
        geoms = [f'<geom type="box" size="{r} {r} 0.003" pos="0 0 0.003" {rgba}/>'] + [
            f'<geom type="box" size="{sx} {sy} {h}" pos="{x} {y} {h}" {rgba}/>'
            for x, y, sx, sy in ((r, 0, t, r + t), (-r, 0, t, r + t), (0, r, r + t, t), (0, -r, r + t, t))]
    return f'<body name="{colour}_{kind}" mocap="true">{"".join(geoms)}</body>'


def build_xml(image_size=64):
    """One body per (colour, shape) and per (colour, kind); an episode uses a few, the rest wait out of view."""
    objects = "".join(_object_xml(c, s) for c in OBJECT_COLOURS for s in SHAPES)
    containers = "".join(_container_xml(c, k) for c in CONTAINER_COLOURS for k in KINDS)
    finger = f'type="box" size="0.004 {FINGER_PAD} 0.025" mass="0.05" condim="4" rgba="0.25 0.25 0.28 1"'
    servo = 'kp="4000" forcerange="-60 60"/><velocity joint="{0}" kv="120" forcerange="-60 60"'
    # shadowsize/offsamples 0 and coarse meshes: a 64x64 frame renders in ~0.2 ms instead of ~25 ms
    return f"""
<mujoco model="lara_pickplace">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP}" integrator="implicitfast" cone="elliptic" impratio="10"/>
  <visual><quality shadowsize="0" offsamples="0" numslices="16" numstacks="2" numquads="1"/>
    <global offwidth="{max(64, image_size)}" offheight="{max(64, image_size)}"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.45 0.45 0.45" specular="0 0 0"/></visual>
  <default><geom friction="1 0.01 0.001" solref="0.01 1"/>
    <default class="obj"><geom condim="4" mass="0.05"/></default></default>
  <worldbody>
    <light pos="0 -0.3 1.0" dir="0 0.3 -1" diffuse="0.4 0.4 0.4" specular="0 0 0"/>
    <geom name="table" type="plane" size="0.6 0.6 0.6" pos="0 0 {TABLE_Z}" rgba="0.55 0.5 0.45 1"/>
    <camera name="front" pos="0 -0.38 0.816" xyaxes="1 0 0 0 0.816 0.38" fovy="32"/>
    <body name="hand" gravcomp="1">
      <joint name="x" type="slide" axis="1 0 0" range="-0.22 0.22"/>
      <joint name="y" type="slide" axis="0 1 0" range="-0.19 0.19"/>
      <joint name="z" type="slide" axis="0 0 1" range="0.02 0.28"/>
      <site name="ee" size="0.004" rgba="1 1 1 0"/>
      <geom name="palm" type="box" size="0.05 0.014 0.01" pos="0 0 0.04" mass="0.3" rgba="0.25 0.25 0.28 1"/>
      <body name="finger_l" gravcomp="1"><joint name="fl" type="slide" axis="-1 0 0" range="0 {FINGER_OPEN}"/>
        <geom name="finger_l" pos="-0.004 0 0.005" {finger}/></body>
      <body name="finger_r" gravcomp="1"><joint name="fr" type="slide" axis="1 0 0" range="0 {FINGER_OPEN}"/>
        <geom name="finger_r" pos="0.004 0 0.005" {finger}/></body>
    </body>
    {objects}{containers}
  </worldbody>
  <contact><exclude body1="finger_l" body2="finger_r"/></contact>
  <!-- one actuator squeezes both fingers equally and the equality keeps them symmetric, as a parallel gripper's
       linkage does: otherwise the held object drifts sideways in the grasp -->
  <tendon><fixed name="grip"><joint joint="fl" coef="0.5"/><joint joint="fr" coef="0.5"/></fixed></tendon>
  <equality><joint joint1="fr" joint2="fl" solref="0.01 1"/></equality>
  <actuator>
    <position joint="x" {servo.format("x")}/><position joint="y" {servo.format("y")}/>
    <position joint="z" {servo.format("z")}/><position tendon="grip" kp="2000" kv="20" forcerange="-40 40"/>
  </actuator>
</mujoco>"""


# ---------------------------------------------------------------- tasks: pure functions of the random generator
@dataclasses.dataclass
class Task:
    instruction: str
    targets: list        # object names in pick order (1 for single, 2 for long)
    container: str       # the target container's name
    distractors: list    # every other object and container in the scene
    names: dict          # name -> spoken phrase, e.g. "obj2" -> "red cube", "cont0" -> "blue bowl"
    bodies: dict = dataclasses.field(default_factory=dict)   # name -> MJCF body, e.g. "obj2" -> "red_cube"
    layout: dict = dataclasses.field(default_factory=dict)   # name -> (x, y, yaw) on the table

    def kind(self, name):
        """'cube' / 'cylinder' for an object, 'bowl' / 'plate' / 'basket' for a container."""
        return self.names[name].split()[1]


def _check_holdout(holdout):
    for combo in holdout:
        if len(combo) != 3 or combo[0] not in OBJECT_COLOURS or combo[1] not in SHAPES or combo[2] not in KINDS:
            raise ValueError(f"holdout entry {combo!r} is not (colour in {OBJECT_COLOURS}, shape in {SHAPES}, "
                             f"container kind in {KINDS})")
    return {tuple(h) for h in holdout}


def _sample_layout(rng, radii, footprints):
    """Random xy centres inside TABLE_XY, at least r_i + r_j + 1 cm apart (room for the open fingers)."""
    # rng.uniform(low, high) draws low + (high - low) * rng.random(): the same numbers (the span is high - low, as
    # uniform computes it), without uniform's checks of its bounds, and the test in plain floats (about a hundred
    # tries per layout)
    bounds = [(-TABLE_XY + fp, (TABLE_XY - fp) - (-TABLE_XY + fp)) for fp in footprints]
    for _ in range(1000):
        xy = []
        for r, (low, span) in zip(radii, bounds):
            for _ in range(50):
                x, y = (low + span * rng.random(2)).tolist()
                if all(math.hypot(x - qx, y - qy) > r + rq + 0.01 for (qx, qy), rq in zip(xy, radii)):
                    xy.append((x, y))
                    break
        if len(xy) == len(radii):
            return [np.array(p) for p in xy]
    raise RuntimeError("could not place the objects without overlap")


def sample_task(rng, suite="single", holdout=(), split="train"):
    """One episode's task: objects, containers, their layout and the instruction, all drawn from `rng`.
    A combination is (target colour, target shape, target container kind). split "train": no target's combination
    is in `holdout`; "holdout": the first target's is (the only one in `single`); "all": no constraint."""
    held_out, n_targets = _check_holdout(holdout), (1 if suite == "single" else 2)
    combos = [(c, s) for c in OBJECT_COLOURS for s in SHAPES]
    conts = [(c, k) for c in CONTAINER_COLOURS for k in KINDS]
    for _ in range(10000):      # rejection sampling: simple, and uniform over the allowed tasks
        objs = [combos[i] for i in rng.choice(len(combos), n_targets + rng.integers(1, 3), replace=False)]
        cons = [conts[i] for i in rng.choice(len(conts), 2, replace=False)]
        held = [(c, s, cons[0][1]) in held_out for c, s in objs[:n_targets]]
        if split == "all" or (split == "train" and not any(held)) or (split == "holdout" and held[0]):
            break
    else:
        raise ValueError(f"split {split!r} cannot be sampled with holdout {sorted(held_out)}")
    obj_names = [f"obj{i}" for i in rng.permutation(len(objs))]    # ids carry no hint of which is the target
    cont_names = [f"cont{i}" for i in rng.permutation(2)]
    names = dict(zip(obj_names, map(" ".join, objs))) | dict(zip(cont_names, map(" ".join, cons)))
    # The big containers first, each kind in random order. The first one laid out lands anywhere and the later ones
    # where there is room left, farther out: with the target's laid out first (LAYOUT_VERSION 1) the target container
    # was the more central one in 70% of layouts (diagnostics.central_target).
    order = [cont_names[i] for i in rng.permutation(2)] + [obj_names[i] for i in rng.permutation(len(objs))]
    is_cont = [n.startswith("cont") for n in order]
    xy = _sample_layout(rng, [0.09 if c else 0.045 for c in is_cont], [0.08 if c else 0.03 for c in is_cont])
    yaws = [0.0 if c else rng.uniform(-0.3, 0.3) for c in is_cont]    # containers stay axis-aligned
    layout = {n: (float(p[0]), float(p[1]), float(yaw)) for n, p, yaw in zip(order, xy, yaws)}
    plate = cons[0][1] == "plate"
    phrases = SINGLE_PHRASES if suite == "single" else LONG_PHRASES
    instruction = phrases[rng.integers(len(phrases))].format(
        o=names[obj_names[0]], o2=names[obj_names[n_targets - 1]], c=names[cont_names[0]],
        **{"in": "on" if plate else "in", "into": "onto" if plate else "into"})
    return Task(instruction, obj_names[:n_targets], cont_names[0], obj_names[n_targets:] + cont_names[1:],
                names, {n: p.replace(" ", "_") for n, p in names.items()}, layout)


# ---------------------------------------------------------------- the environment
class PickPlaceEnv(gym.Env):
    """obs = {"image": uint8 (H, W, 3), "state": float32 [ee x, y, z, gripper opening (1 = open)]};
    action in [-1, 1]^4 = [dx, dy, dz] * MAX_DELTA metres, gripper (> 0 close, <= 0 open); out-of-range is clipped."""
    metadata = {"render_modes": ["rgb_array"], "render_fps": round(1 / (TIMESTEP * N_SUBSTEPS))}

    def __init__(self, suite="single", image_size=64, max_steps=None, holdout=(), split="train",
                 render_mode="rgb_array"):
        if suite not in MAX_STEPS or split not in ("train", "holdout", "all") or render_mode != "rgb_array":
            raise ValueError(f"suite must be single|long (got {suite!r}), split train|holdout|all (got {split!r}), "
                             f"render_mode rgb_array (got {render_mode!r})")
        self.holdout = tuple(map(tuple, holdout))
        if not _check_holdout(self.holdout) and split == "holdout":
            raise ValueError("split='holdout' needs a non-empty holdout list, e.g. holdout=sim.HOLDOUT")
        self.suite, self.split, self.image_size, self.render_mode = suite, split, image_size, render_mode
        self.max_steps = max_steps or MAX_STEPS[suite]
        self.model = mujoco.MjModel.from_xml_string(build_xml(image_size))
        self.data = mujoco.MjData(self.model)
        self.renderer = mujoco.Renderer(self.model, image_size, image_size)
        self.cam, self.ee_site = self.model.camera("front").id, self.model.site("ee").id
        self.finger_geoms = {self.model.geom("finger_l").id, self.model.geom("finger_r").id}
        self._local_points = {}       # geom id -> its outline points in its own frame (_geom_points)
        lo, hi = self.model.jnt_range[:3, 0], self.model.jnt_range[:3, 1]     # the hand cannot leave its joints
        self.observation_space = gym.spaces.Dict({
            "image": gym.spaces.Box(0, 255, (image_size, image_size, 3), np.uint8),
            "state": gym.spaces.Box(np.append(lo, 0).astype(np.float32), np.append(hi, 1).astype(np.float32))})
        self.action_space = gym.spaces.Box(-1.0, 1.0, (4,), np.float32)
        self.task = None

    # --- ground truth, read by the expert, the annotation pipeline and the tests
    def _body(self, name):
        return self.model.body(self.task.bodies[name])

    def body_pos(self, name):
        return self.data.xpos[self._body(name).id].copy()

    def ee_pos(self):
        return self.data.site_xpos[self.ee_site].copy()

    def gripper_opening(self):
        return float(np.clip(self.data.qpos[3:5].mean() / FINGER_OPEN, 0, 1))

    def place(self, name, xyz, yaw=0.0):
        """Teleport an object (free body) or a container (mocap body) to xyz, at rest."""
        body, quat = self._body(name), [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]
        if body.mocapid[0] >= 0:
            self.data.mocap_pos[body.mocapid[0]], self.data.mocap_quat[body.mocapid[0]] = xyz, quat
        else:
            adr, dof = self.model.jnt_qposadr[body.jntadr[0]], self.model.jnt_dofadr[body.jntadr[0]]
            self.data.qpos[adr:adr + 7], self.data.qvel[dof:dof + 6] = [*xyz, *quat], 0
        mujoco.mj_forward(self.model, self.data)

    # --- the camera: MuJoCo's own pinhole (fovy, cam_xpos, cam_xmat); image row 0 is the top
    def project(self, points):
        """World points (..., 3) -> continuous pixel coordinates (..., 2) as (u = column, v = row)."""
        pc = (np.asarray(points, float) - self.data.cam_xpos[self.cam]) @ self.data.cam_xmat[self.cam].reshape(3, 3)
        f = 0.5 * self.image_size / np.tan(np.deg2rad(self.model.cam_fovy[self.cam]) / 2)
        depth, c = -pc[..., 2], self.image_size / 2     # a MuJoCo camera looks down its -z axis, with y up
        return np.stack([c + f * pc[..., 0] / depth, c - f * pc[..., 1] / depth], -1)

    def _geom_points(self, g):
        """World points (P, 3) that trace geom g's outline: its points in its own frame (fixed for the model's
        lifetime, so made once: they were a third of the data collection's time), moved by its pose."""
        local = self._local_points.get(g)
        if local is None:
            size = self.model.geom_size[g]
            if self.model.geom_type[g] == mujoco.mjtGeom.mjGEOM_CYLINDER:   # two rings trace a cylinder's outline
                a = np.linspace(0, 2 * np.pi, 24, endpoint=False)
                local = np.concatenate([np.c_[size[0] * np.cos(a), size[0] * np.sin(a), np.full(24, z)]
                                        for z in (-size[1], size[1])])
            else:                                                           # a box's 8 corners
                local = np.array(np.meshgrid(*[[-s, s] for s in size])).reshape(3, -1).T
            self._local_points[g] = local
        return self.data.geom_xpos[g] + local @ self.data.geom_xmat[g].reshape(3, 3).T

    def bbox(self, name):
        """Normalised image bbox [x1, y1, x2, y2] (x = column / W, y = row / H) of an object or container."""
        b = self._body(name)
        pts = np.concatenate([self._geom_points(g) for g in range(b.geomadr[0], b.geomadr[0] + b.geomnum[0])])
        uv = self.project(pts) / self.image_size
        return np.clip(np.concatenate([uv.min(0), uv.max(0)]), 0, 1)

    def slot_bbox(self, cont_pos, slot, box):
        """Normalised image box of a target put down at `slot` (slot_offset) in a container at cont_pos, as big as the
        target's own box `box` (..., 4) (vectorised over leading dims): where the expert will lower it."""
        cont_pos = np.asarray(cont_pos, float)
        rest = np.concatenate([cont_pos[..., :2] + slot, cont_pos[..., 2:] + PLACE_Z], -1)
        centre, half = self.project(rest) / self.image_size, (np.asarray(box)[..., 2:] - np.asarray(box)[..., :2]) / 2
        return np.clip(np.concatenate([centre - half, centre + half], -1), 0, 1)

    def slot(self, index):
        """slot_offset of target `index` of the current task: (x, y) from the container's centre, where the scripted
        expert puts it (without its jitter), given where the first target lies now."""
        c = self.body_pos(self.task.container)
        return slot_offset(len(self.task.targets), index, self.body_pos(self.task.targets[0])[:2] - c[:2])

    def place_point(self, index):
        """Where the scripted expert sets target `index` of the current task down (without its jitter): its slot, at
        the height of a placed object's centre, (x, y, z) in metres."""
        c = self.body_pos(self.task.container)
        return np.append(c[:2] + self.slot(index), c[2] + PLACE_Z)

    def place_bbox(self, index):
        """slot_bbox of target `index` of the current task, where the scripted expert puts it (without its jitter)."""
        task = self.task
        return self.slot_bbox(self.body_pos(task.container), self.slot(index), self.bbox(task.targets[index]))

    # --- gymnasium API
    def reset(self, *, seed=None, options=None):
        info = self.reset_world(seed=seed)
        return self._obs(), info

    def reset_world(self, *, seed=None):
        """reset without the observation: the seed's task laid out and the hand at its start, nothing rendered, for
        callers that move things before they look (data.GroundingQuestions). Returns reset's info."""
        super().reset(seed=seed)
        self.task = sample_task(self.np_random, self.suite, self.holdout, self.split)
        mujoco.mj_resetData(self.model, self.data)
        for i in range(self.model.nbody):     # bodies not in this episode wait far outside the camera's view
            b = self.model.body(i)
            if b.mocapid[0] >= 0:
                self.data.mocap_pos[b.mocapid[0]] = [-3.0 - 0.4 * i, 3.0, 0]
            elif b.jntnum[0] == 1 and self.model.jnt_type[b.jntadr[0]] == mujoco.mjtJoint.mjJNT_FREE:
                adr = self.model.jnt_qposadr[b.jntadr[0]]
                self.data.qpos[adr:adr + 7] = [3.0 + 0.3 * i, 3.0, HALF, 1, 0, 0, 0]
        for name, (x, y, yaw) in self.task.layout.items():
            self.place(name, [x, y, TABLE_Z + (0 if name.startswith("cont") else HALF)], yaw)
        start = self.np_random.uniform([-0.08, -0.12, 0.16], [0.08, -0.06, 0.2])
        self.data.qpos[:5] = [*start, FINGER_OPEN, FINGER_OPEN]
        self.data.ctrl[:] = [start[0], 0, start[1], 0, start[2], 0, FINGER_OPEN]
        self.setpoint, self.finger_target, self.t = start, FINGER_OPEN, 0
        self.arrived, self.arrived_last, self.placed = {}, {}, set()   # targets in the container (_note_placements)
        mujoco.mj_forward(self.model, self.data)
        return self._info(False)

    def _check_action(self, action):
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (4,):
            raise ValueError(f"action must have shape (4,) = [dx, dy, dz, gripper], got shape {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action must be finite, got {a.tolist()} (NaN or inf)")
        return np.clip(a, -1.0, 1.0)

    def step(self, action):
        if self.task is None:
            raise RuntimeError("call reset() before step()")
        self.move(action)
        success = self._success()
        return self._obs(), float(success), success, (not success) and self.t >= self.max_steps, self._info(success)

    def move(self, action):
        """The physics of one step, nothing rendered: what step() does before it looks (the diagnostics that play an
        expert on from a copy of the world, diagnostics.true_cot)."""
        a, ee, old = self._check_action(action), self.ee_pos(), self.setpoint
        # integrate the setpoint, but never more than 3 cm ahead of the hand (no wind-up when pushing on the table)
        self.setpoint = np.clip(np.clip(old + a[:3] * MAX_DELTA, EE_LOW, EE_HIGH), ee - 0.03, ee + 0.03)
        goal = 0.0 if a[3] > 0 else FINGER_OPEN
        self.finger_target += np.clip(goal - self.finger_target, -FINGER_SPEED, FINGER_SPEED)
        self.data.ctrl[1:6:2] = (self.setpoint - old) / (TIMESTEP * N_SUBSTEPS)   # velocity feed-forward: no lag
        self.data.ctrl[6] = self.finger_target
        for k in range(1, N_SUBSTEPS + 1):      # the position setpoint moves along a ramp within the step
            self.data.ctrl[0:6:2] = old + (self.setpoint - old) * k / N_SUBSTEPS
            mujoco.mj_step(self.model, self.data)
        self.t += 1
        self._note_placements()

    def copy_from(self, other):
        """This env becomes a copy of `other` as it is now (same suite): its task, the whole MuJoCo state and the
        step's bookkeeping, so that moving this one leaves `other` as it was."""
        if other.task is None or other.suite != self.suite:
            raise ValueError("copy_from needs a reset env of the same suite")
        self.task = other.task
        mujoco.mj_copyData(self.data, self.model, other.data)
        self.setpoint, self.finger_target, self.t = other.setpoint.copy(), float(other.finger_target), other.t
        self.arrived, self.arrived_last, self.placed = dict(other.arrived), dict(other.arrived_last), set(other.placed)

    def _obs(self):
        state = np.append(self.ee_pos(), self.gripper_opening()).astype(np.float32)
        space = self.observation_space["state"]
        return {"image": self.render(), "state": np.clip(state, space.low, space.high)}

    def _info(self, success):
        return {"instruction": self.task.instruction, "success": success, "task": self.task,
                "objects": {n: self.body_pos(n) for n in self.task.bodies}}

    def render(self):
        self.renderer.update_scene(self.data, camera=self.cam)
        return self.renderer.render()

    def close(self):
        self.renderer.close()

    # --- success: every target inside the target container's footprint, low, at rest, touched by no finger, and
    # (`long`) put there in the order the instruction names them
    def in_container(self, name, container=None):
        """name lies inside `container` (default: the target container), on its base."""
        container = container or self.task.container
        kind, p, c = self.task.kind(container), self.body_pos(name), self.body_pos(container)
        d = np.abs(p[:2] - c[:2])
        inside = d.max() < INNER[kind] if kind == "basket" else np.hypot(*d) < INNER[kind]
        return bool(inside and p[2] < c[2] + BASE_TOP[kind] + HALF + 0.01)    # resting on the base, not stacked

    def _fingers_on(self, name):
        g = self._body(name).geomadr[0]
        return {(c.geom2 if c.geom1 == g else c.geom1) for c in self.data.contact[:self.data.ncon]
                if g in (c.geom1, c.geom2)} & self.finger_geoms

    def held(self, name):
        """Touched by a finger (either; open or closed)."""
        return bool(self._fingers_on(name))

    def grasped(self, name):
        """Between both fingers: in the hand's grip, not merely pushed by one of them."""
        return self._fingers_on(name) == self.finger_geoms

    def _note_placements(self):
        """Update `placed`, the targets that lie released in the container now, and record per target the first step
        it came to lie there (`arrived`) and the last (`arrived_last`): `long`'s success asks for the named order."""
        now = {n for n in self.task.targets if self.in_container(n) and not self.held(n)}
        for name in now - self.placed:
            self.arrived.setdefault(name, self.t)
            self.arrived_last[name] = self.t
        self.placed = now

    def in_order(self):
        """Each target (after the first) last came to the container after the one named before it first lay there:
        the instruction's "X, then Y" kept. A second object taken out again and put back after the first counts."""
        t = self.task.targets
        return all(a in self.arrived and b in self.arrived_last and self.arrived[a] <= self.arrived_last[b]
                   for a, b in zip(t, t[1:]))

    def _success(self):
        """Every target in `placed` (this step's _note_placements) and at rest, put there in the named order."""
        for name in self.task.targets:
            dof = self.model.jnt_dofadr[self._body(name).jntadr[0]]
            if name not in self.placed or np.linalg.norm(self.data.qvel[dof:dof + 3]) > 0.1:
                return False
        return self.in_order()


# ---------------------------------------------------------------- the scripted expert
HOLD_DIST = 0.025    # metres: a target farther than this from the end effector is not in the hand


SLOT_FIRST = 0.032   # metres: the first target of `long` goes this far before the container's centre
SLOT_APART = 0.064   # and the second at least this far from wherever the first came to rest (centres) ...
SLOT_MAX = 0.032     # ... but never farther than this from the centre
if os.environ.get("LARA_SLOTS"):   # an experiment (EXPERIMENTS.md, twelfth round): LARA_SLOTS=first,apart,max in metres
    SLOT_FIRST, SLOT_APART, SLOT_MAX = (float(v) for v in os.environ["LARA_SLOTS"].split(","))
_SPOT = os.environ.get("LARA_SINGLE_SPOT", "centre")
if _SPOT not in ("centre", "first"):
    raise SystemExit(f"LARA_SINGLE_SPOT={_SPOT!r}: use 'centre' (the default) or 'first'")
SINGLE_AT_FIRST = _SPOT == "first"
"""`single`'s target goes to the container's centre (False), or to the spot of `long`'s first target (an experiment,
LARA_SINGLE_SPOT=first: one spot for the first object in both suites, EXPERIMENTS.md, thirteenth round)"""


def slot_offset(n_targets, index, first_rel):
    """Where target `index` goes in the container, (x, y) from its centre: the centre (single), or two spots in
    `long`, the first SLOT_FIRST before the centre, the second opposite wherever the first came to rest, SLOT_APART
    from it (at least SLOT_FIRST, at most SLOT_MAX from the centre) (first_rel: the first target's x, y from the
    container's centre; arrays of any leading shape)."""
    first_rel = np.asarray(first_rel, float)
    if n_targets == 1 and not SINGLE_AT_FIRST:
        return np.zeros_like(first_rel)
    if index == 0:           # (single too, with SINGLE_AT_FIRST)
        return np.broadcast_to([0.0, -SLOT_FIRST], first_rel.shape).copy()
    r = np.linalg.norm(first_rel, axis=-1, keepdims=True)
    return -np.clip(SLOT_APART - r, SLOT_FIRST, SLOT_MAX) * first_rel / (r + 1e-9)


class ScriptedExpert:
    """reach above the target, descend, close, lift, carry over the container, lower, open, retreat (then the next
    target in `long`). Reads ground truth from the env; small seeded jitter in goals, heights, waits and actions.
    `phase` and `target_index` describe the action just returned by act()."""
    PHASES = ("reach", "descend", "close", "lift", "carry", "lower", "open", "retreat")

    def __init__(self, env, seed=None):
        self.env, self.rng, self.task = env, np.random.default_rng(seed), None

    def _start_target(self, index):
        r = self.rng
        self.target_index, self.phase, self.wait, self.hold, self.opening = index, "reach", 0, None, 1.0
        self.jitter, self.place_jitter = r.uniform(-0.002, 0.002, 2), r.uniform(-0.003, 0.003, 2)
        self.hover_z, self.carry_z = r.uniform(0.09, 0.1), r.uniform(0.11, 0.13)   # fingertips are 2 cm lower
        self.n_close, self.n_open = r.integers(2, 5), r.integers(1, 3)
        self.place_z = BASE_TOP[self.task.kind(self.task.container)] + HALF + r.uniform(0.01, 0.016)

    def resume(self):
        """Take over an episode in progress (another policy drove until now): read the target and the phase off the
        world instead of this expert's own history. The first target not yet in the container is the one; held
        between both fingers it is lifted and carried on, else the hand opens and reaches for it again (or, already
        open just above it, descends). The next act() goes on from there."""
        env = self.env
        self.task = env.task
        placed = [env.in_container(n) and not env.held(n) for n in self.task.targets]
        self._start_target(next((i for i, p in enumerate(placed) if not p), len(placed) - 1))
        obj, ee = env.body_pos(self.task.targets[self.target_index]), env.ee_pos()
        if env.grasped(self.task.targets[self.target_index]) and np.linalg.norm(obj - ee) < HOLD_DIST:
            self.phase = "lift"
        elif env.gripper_opening() > 0.95 and np.all(np.abs(obj[:2] + self.jitter - ee[:2]) < 0.006) \
                and obj[2] < ee[2] < self.hover_z + 0.02:
            self.phase = "descend"

    def _slot(self):
        return self.env.slot(self.target_index) + self.place_jitter

    def act(self, obs=None):
        env = self.env
        if self.task is not env.task:          # a new episode
            self.task = env.task
            self._start_target(0)
        ee = env.ee_pos()
        for _ in range(len(self.PHASES)):       # advance through phases whose goal is already reached
            obj = env.body_pos(self.task.targets[self.target_index])
            goal, close, done = self._plan(ee, obj, env.body_pos(self.task.container))
            if not done:
                break
            self._advance(goal)
        self.opening = env.gripper_opening()
        a = np.clip((goal - ee) / MAX_DELTA, -1, 1) + self.rng.normal(0, 0.03, 3)
        return np.clip(np.append(a, 1.0 if close else -1.0), -1, 1).astype(np.float32)

    def _plan(self, ee, obj, cont):
        """(goal xyz for the end effector, close the gripper?, phase finished?) for the current phase."""
        p, near = self.phase, lambda g, tol: bool(np.all(np.abs(g - ee) < tol))
        above_obj = np.append(obj[:2] + self.jitter, self.hover_z)
        offset = obj[:2] - ee[:2] if p in ("carry", "lower") else 0     # where in the fingers the object sits
        over_cont = np.append(cont[:2] + self._slot() - offset, self.carry_z)
        if p in ("lift", "carry", "lower") and np.linalg.norm(obj - ee) > HOLD_DIST:   # it slipped out: start again
            self.phase, self.wait = "reach", 0
            return above_obj, False, False
        if p == "reach":
            return above_obj, False, near(above_obj, [0.006, 0.006, 0.02])
        if p == "descend":
            grasp = np.append(obj[:2] + self.jitter, obj[2])
            return grasp, False, near(grasp, [0.004, 0.004, 0.004])
        if p == "close":        # until the fingers stop moving on the object, plus a few steps to build the squeeze
            self.wait += abs(self.env.gripper_opening() - self.opening) < 0.01
            return self.hold, True, self.wait > self.n_close
        if p == "lift":
            return np.append(ee[:2], self.carry_z), True, ee[2] > self.carry_z - 0.015
        if p == "carry":
            return over_cont, True, near(over_cont, [0.006, 0.006, 0.03])
        if p == "lower":
            low = np.append(over_cont[:2], cont[2] + self.place_z)
            return low, True, near(low, [0.006, 0.006, 0.005])
        if p == "open":         # until the fingers are fully open, so that retreating cannot drag the object along
            self.wait += self.env.gripper_opening() > 0.95
            return self.hold, False, self.wait > self.n_open
        done = ee[2] > self.carry_z - 0.01 and self.target_index + 1 < len(self.task.targets)
        return np.append(ee[:2], self.carry_z), False, done          # retreat: straight up, clear of what it placed

    def _advance(self, goal):
        if self.phase == "retreat":
            self._start_target(self.target_index + 1)
            return
        self.phase = self.PHASES[self.PHASES.index(self.phase) + 1]
        self.wait, self.hold = 0, goal      # close and open hold the hand where descend and lower left it


class FumblingExpert(ScriptedExpert):
    """The scripted expert with one botched grasp, to drive the unrecorded start of a recovery episode
    (data.record_episode with fumble): on one target of the task (drawn per seed) it either closes beside it
    ("miss": the grasp point FUMBLE_MISS away, so the fingers shut on nothing) or grasps it and loses it early in the
    lift ("slip": once the fingers are 6 cm up the target is put back on the table beneath them, and they shut on
    nothing), then goes on raising the empty closed hand to a height drawn per seed (one below the grasp: at once).
    There it sets `hand_over`, and the clean expert takes over from that state (ScriptedExpert.resume: open, reach for
    the target again). That is the state a trained policy stood still in at the end of most idle `long` episodes:
    fingers shut on nothing, a target still on the table (EXPERIMENTS.md, thirty-fifth round)."""

    def __init__(self, env, seed=None):
        super().__init__(env, seed)
        self.draw, self.hand_over = np.random.default_rng([0 if seed is None else seed, 13]), False
        self.kind = ("miss", "slip")[int(self.draw.integers(2))]
        # how high the empty hand rises before the hand-over (below the grasp: at once, beside the target)
        self.rise_z = self.draw.uniform(EE_LOW[2], EE_HIGH[2])
        self.slip_at = int(self.draw.integers(2, 7))          # lift steps before a slip
        self.fumbling, self.steps = False, 0

    def _start_target(self, index):
        super()._start_target(index)
        if index == 0:       # the task is known now: which target is fumbled
            self.fumble_target = int(self.draw.integers(len(self.task.targets)))
        if index == self.fumble_target:
            self.rest_z = self.env.body_pos(self.task.targets[index])[2]
        if index == self.fumble_target and self.kind == "miss":
            obj = self.env.body_pos(self.task.targets[index])[:2]
            # beside it across the fingers' closing axis (x), so that neither finger comes down on it; on the
            # side the hand can reach
            side = self.draw.choice([-1.0, 1.0])
            if abs(obj[1] + side * FUMBLE_MISS) > EE_HIGH[1] - 0.01:
                side = -side
            offset = np.array([self.draw.uniform(-0.01, 0.01), side * FUMBLE_MISS])
            self.jitter = self.jitter + offset

    def act(self, obs=None):
        env = self.env
        if self.task is not env.task:
            self.task = env.task
            self._start_target(0)
        if self.target_index == self.fumble_target and self.phase == "lift" and not self.fumbling:
            self.steps += 1              # lift steps so far (a miss: the first one already rises on nothing)
            # a slip once the fingertips are clear of where the object will lie (6 cm up)
            if self.kind == "miss" or (self.steps > self.slip_at and env.ee_pos()[2] > self.rest_z + 0.06):
                self.fumbling, self.steps = True, 0
        if self.fumbling:
            self.steps += 1
            ee, name = env.ee_pos(), self.task.targets[self.target_index]
            if self.kind == "slip" and self.steps == 1:      # it slips out of the shut fingers, back onto the table
                p, q = env.body_pos(name), env.data.xquat[env._body(name).id]
                env.place(name, [p[0], p[1], self.rest_z], yaw=2 * np.arctan2(q[3], q[0]))
            self.hand_over = ee[2] >= self.rise_z - 0.01 or self.steps > 60
            a = np.clip((np.append(ee[:2], self.rise_z) - ee) / MAX_DELTA, -1, 1) + self.rng.normal(0, 0.03, 3)
            return np.clip(np.append(a, 1.0), -1, 1).astype(np.float32)
        return super().act(obs)

    def _plan(self, ee, obj, cont):
        if self.target_index == self.fumble_target and self.phase == "lift":   # no "it slipped: start again" here
            return np.append(ee[:2], self.carry_z), True, False
        return super()._plan(ee, obj, cont)


FUMBLE_MISS = 0.045      # metres in y: a grasp point this far beside an object closes on nothing
                         # (its half-width 2.5 cm + a finger pad's 1 cm + 1 cm)


for _id, _suite in (("LaRA/PickPlace-v0", "single"), ("LaRA/PickPlaceLong-v0", "long")):
    if _id not in gym.registry:
        gym.register(id=_id, entry_point=PickPlaceEnv, kwargs={"suite": _suite})


# ---------------------------------------------------------------- scripts
def run_expert_episode(env, seed):
    obs, info = env.reset(seed=seed)
    expert = ScriptedExpert(env, seed=seed)
    for t in range(env.max_steps):
        obs, _, terminated, truncated, info = env.step(expert.act(obs))
        if terminated or truncated:
            break
    return info["success"], t + 1


def machine_facts():
    cpu = next((line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name")),
               platform.processor())
    return (f"machine: {cpu}, {os.cpu_count()} cores, python {platform.python_version()}, mujoco {mujoco.__version__}, "
            f"MUJOCO_GL={os.environ.get('MUJOCO_GL')}")


def check_expert(n_single=100, n_long=50):
    for suite, n in (("single", n_single), ("long", n_long)):
        env = PickPlaceEnv(suite=suite, split="all")
        wins, lengths = zip(*[run_expert_episode(env, seed) for seed in range(n)])
        print(f"{suite}: expert success {sum(wins)}/{n} = {np.mean(wins):.1%}, episode length mean "
              f"{np.mean(lengths):.1f} (min {min(lengths)}, max {max(lengths)}) steps; seeds 0..{n - 1}, "
              f"split all, max_steps {env.max_steps}")
        env.close()


def bench(n_steps=3000):
    os.sched_setaffinity(0, {0})       # one core; set before the env exists so the renderer's threads inherit it
    env = PickPlaceEnv(suite="single", split="all")
    expert, seed = ScriptedExpert(env, seed=0), 0
    obs, _ = env.reset(seed=seed)
    start = time.perf_counter()
    for _ in range(n_steps):           # expert actions, so contacts and grasps are part of the cost
        obs, _, terminated, truncated, _ = env.step(expert.act(obs))
        if terminated or truncated:
            seed += 1
            obs, _ = env.reset(seed=seed)
    total = time.perf_counter() - start
    t0 = time.perf_counter()
    for _ in range(1000):
        env.render()
    render_ms = time.perf_counter() - t0
    rng, t0 = np.random.default_rng(0), time.perf_counter()
    for _ in range(1000):              # what every fresh grounding scene of Stages I-III draws first
        sample_task(rng, "long")
    print(f"{n_steps} env steps of the expert (image {env.image_size}x{env.image_size}, {N_SUBSTEPS} x "
          f"{TIMESTEP * 1000:.0f} ms physics per step, {seed} resets included), 1 core: {n_steps / total:.0f} steps/s; "
          f"the render alone {render_ms:.2f} ms/frame; a `long` task drawn (sample_task) "
          f"{time.perf_counter() - t0:.2f} ms")


def save_png(path, img):
    """A minimal PNG writer, so that looking at a frame needs no imaging package."""
    chunk = lambda tag, data: struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data))
    raw = b"".join(b"\x00" + row.tobytes() for row in img)
    header = struct.pack(">IIBBBBB", img.shape[1], img.shape[0], 8, 2, 0, 0, 0)
    with open(path, "wb") as f:
        f.write(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(raw)))
        f.write(chunk(b"IEND", b""))


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--check-expert", action="store_true", help="expert success on 100 single + 50 long episodes")
    parser.add_argument("--bench", action="store_true", help="env steps/s including rendering, on one core")
    parser.add_argument("--save-image", metavar="PATH", help="write the first frame of --seed at 256x256 as a PNG")
    parser.add_argument("--seed", type=int, default=0, help="seed for --save-image")
    parser.add_argument("--suite", default="single", choices=list(MAX_STEPS), help="suite for --save-image")
    args = parser.parse_args()
    print("command: python sim.py", " ".join(sys.argv[1:]))
    print(machine_facts())
    if args.check_expert:
        check_expert()
    if args.bench:
        bench()
    if args.save_image:
        env = PickPlaceEnv(suite=args.suite, image_size=256, split="all")
        save_png(args.save_image, env.reset(seed=args.seed)[0]["image"])
        print(f"wrote {args.save_image}: {env.task.instruction}")
