"""A scripted pick-and-place expert for LIBERO, reading object poses from the simulator.

LIBERO ships no scripted policies and its human demonstrations cannot be
downloaded here, so demonstrations come from this expert. It solves tasks
whose BDDL goal is one ``(On obj target)`` or ``(In obj target_region)``
predicate (all of LIBERO-Spatial and LIBERO-Object):

1. read the object to move and the target from the goal (a region such as
   ``basket_1_contain_region`` stands for the object it belongs to);
2. choose a grasp from the object's collision boxes: objects narrower than
   the open gripper are grasped at their centre, wider ones (bowls) by the
   rim on the side facing away from their nearest neighbour;
3. move above the grasp, descend, close the gripper, lift;
4. move the held object above the target (keeping the hand-to-object offset
   measured after the lift), descend until its bottom is just above the
   target's top (a plate's surface, a basket's rim), open the gripper so that
   it drops the last centimetre, and back off upwards.

Every phase is a position target for the delta end-effector controller
(proportional steps, clipped to [-1, 1]) with a step budget, so a blocked
phase moves on instead of stalling. The orientation is held at the one the
episode starts with. Fingers close along the world y axis in LIBERO's
tabletop scenes (the hand points down, as reset leaves it).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from wam4d.errors import Wam4dError

GRIPPER_OPEN, GRIPPER_CLOSE = -1.0, 1.0
MAX_GRASP_WIDTH = 0.07  # objects narrower than this along y are grasped whole (m)
CONTROL_STEP = 0.05  # metres per step of a unit position action (OSC output_max)
HOVER = 0.10  # height above the object top for the approach (m)
LIFT = 0.16  # lift height above the table (m)
RIM_INSET = 0.012  # rim grasp: distance inwards from the outer wall (m)
PLACE_CLEARANCE = 0.015  # gap between the held object's bottom and the target's top at release (m)


@dataclass(frozen=True)
class Box:
    """World axis-aligned bounds of an object's collision geometry."""

    lo: np.ndarray
    hi: np.ndarray

    @property
    def center(self) -> np.ndarray:
        return 0.5 * (self.lo + self.hi)

    @property
    def size(self) -> np.ndarray:
        return self.hi - self.lo


def _descends(model: Any, body: int, root: int) -> bool:
    while body > 0:
        if body == root:
            return True
        body = int(model.body_parentid[body])
    return False


def object_box(model: Any, data: Any, root_body: str) -> Box:
    """Collision bounds of the body ``root_body`` and all bodies below it (current pose)."""
    root = model.body(root_body).id
    corners = []
    signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)
    for g in range(model.ngeom):
        if not (model.geom_contype[g] or model.geom_conaffinity[g]):
            continue  # visual-only mesh
        if not _descends(model, int(model.geom_bodyid[g]), root):
            continue
        centre, half = model.geom_aabb[g, :3], model.geom_aabb[g, 3:]
        local = centre + signs * half
        corners.append(data.geom_xpos[g] + local @ data.geom_xmat[g].reshape(3, 3).T)
    if not corners:
        raise Wam4dError(f"LIBERO expert: body {root_body!r} has no collision geometry to grasp")
    pts = np.concatenate(corners)
    return Box(pts.min(0), pts.max(0))


def goal_objects(problem: dict[str, Any]) -> tuple[str, str, str]:
    """``(predicate, object to move, target object)`` of a parsed BDDL problem's goal.

    Fails naming the goal when it is not one pick-and-place predicate.
    """
    goal = problem["goal_state"]
    objects = [name for names in problem["objects"].values() for name in names]
    if len(goal) != 1 or len(goal[0]) != 3 or str(goal[0][0]).lower() not in ("on", "in"):
        raise Wam4dError(f"the LIBERO expert cannot solve goal {goal}: it places one object on or in "
                         "another ((On obj target) or (In obj region)), as in libero_spatial and "
                         "libero_object")
    pred, obj, target = str(goal[0][0]).lower(), goal[0][1], goal[0][2]
    if target not in objects:  # a region of an object, e.g. basket_1_contain_region
        owners = [name for name in objects if target.startswith(name + "_")]
        if not owners:
            raise Wam4dError(f"the LIBERO expert cannot solve goal {goal}: target {target!r} is "
                             f"neither a movable object nor a region of one ({', '.join(objects)})")
        target = max(owners, key=len)
    if obj not in objects:
        raise Wam4dError(f"the LIBERO expert cannot solve goal {goal}: {obj!r} is not a movable "
                         f"object ({', '.join(objects)})")
    return pred, obj, target


@dataclass
class Phase:
    """Drive the hand to ``target`` with the gripper at ``grip``, for at most ``budget`` steps."""

    name: str
    target: np.ndarray | None  # None: hold the position (gripper-only phases)
    grip: float
    budget: int
    tol: float = 0.008
    min_steps: int = 0


class PickPlaceExpert:
    """Closed-loop scripted policy: call :meth:`act` with the task after every step."""

    def __init__(self, task: Any):
        env = task.env.env
        self.model, self.data = task.model, task.data
        self.pred, self.obj, self.target = goal_objects(env.parsed_problem)
        self._root = {name: env.objects_dict[name].root_body for name in (self.obj, self.target)}
        self._others = [o.root_body for name, o in env.objects_dict.items()
                        if name not in (self.obj, self.target)]
        self.phases: list[Phase] = []
        self._step = 0
        self._hold: np.ndarray | None = None
        self._plan_pick(task.proprio()[:3])

    # -- planning ---------------------------------------------------------
    def box(self, name: str) -> Box:
        return object_box(self.model, self.data, self._root[name])

    def grasp_point(self) -> np.ndarray:
        """Where the grip site closes on the object: centre, or the rim of a wide object."""
        box = self.box(self.obj)
        c = box.center.copy()
        if box.size[1] <= MAX_GRASP_WIDTH:
            c[2] = box.hi[2] - min(0.03, 0.5 * box.size[2])
            return c
        side = self._free_side(box)
        c[1] = (box.hi[1] if side > 0 else box.lo[1]) - side * RIM_INSET
        c[2] = box.hi[2] - 0.02
        return c

    def _free_side(self, box: Box) -> float:
        """+1 or -1: the y side of ``box`` farther from other objects (the outer finger goes there)."""
        others = [self.data.xpos[self.model.body(b).id] for b in self._others]
        if not others:
            return 1.0
        score = {}
        for side in (1.0, -1.0):
            edge = box.center + np.array([0.0, side * 0.5 * box.size[1], 0.0])
            score[side] = min(np.linalg.norm((edge - p)[:2]) for p in others)
        return max(score, key=score.get)

    def _plan_pick(self, hand: np.ndarray) -> None:
        g = self.grasp_point()
        above = g + np.array([0.0, 0.0, HOVER])
        above[2] = max(above[2], hand[2] - 0.05)
        self.phases = [
            Phase("approach", above, GRIPPER_OPEN, 80, tol=0.01),
            Phase("descend", g, GRIPPER_OPEN, 40, tol=0.006),
            Phase("close", None, GRIPPER_CLOSE, 12, min_steps=12),
            Phase("lift", g + np.array([0.0, 0.0, LIFT]), GRIPPER_CLOSE, 40, tol=0.02),
        ]

    def _plan_place(self, hand: np.ndarray) -> None:
        held, tgt = self.box(self.obj), self.box(self.target)
        offset = hand - held.center
        over = tgt.center + offset
        over[2] = hand[2]
        down = over.copy()  # the held object's bottom just above the target's top (a container's rim)
        down[2] = tgt.hi[2] + PLACE_CLEARANCE + (hand[2] - held.lo[2])
        self.phases += [
            Phase("carry", over, GRIPPER_CLOSE, 80, tol=0.01),
            Phase("lower", down, GRIPPER_CLOSE, 40, tol=0.008),
            Phase("release", None, GRIPPER_OPEN, 10, min_steps=10),
            Phase("retreat", down + np.array([0.0, 0.0, 0.08]), GRIPPER_OPEN, 30, tol=0.02),
        ]

    # -- acting -----------------------------------------------------------
    @property
    def phase(self) -> Phase | None:
        return self.phases[0] if self.phases else None

    def _finished(self, ph: Phase, hand: np.ndarray) -> bool:
        if self._step >= ph.budget:
            return True
        if ph.target is None or self._step < ph.min_steps:
            return False
        return bool(np.linalg.norm(ph.target - hand) < ph.tol)

    def act(self, proprio: np.ndarray) -> np.ndarray:
        """The 7-d action for the current end-effector state ``proprio`` (8-d, LiberoTask)."""
        hand = np.asarray(proprio[:3], dtype=np.float64)
        while self.phases and self._finished(self.phases[0], hand):
            done = self.phases.pop(0)
            self._step = 0
            if done.name == "lift":  # the object is held: plan the place from where it is now
                self._plan_place(hand)
        if self._step == 0:
            self._hold = hand.copy()
        action = np.zeros(7)
        ph = self.phase
        if ph is None:  # finished: stay still, open
            action[6] = GRIPPER_OPEN
            return action.astype(np.float32)
        target = ph.target if ph.target is not None else self._hold
        action[:3] = np.clip((target - hand) / CONTROL_STEP, -1.0, 1.0)
        action[6] = ph.grip
        self._step += 1
        return action.astype(np.float32)
