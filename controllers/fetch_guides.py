"""Guides for the Fetch tasks: proportional controllers with conditional logic.

Each guide is a pure, batched function of ``(obs [B, 25 or 10], goal [B, 3])`` to actions
``[B, 4]`` in ``[-1, 1]`` (Cartesian gripper motion, 5 cm per unit, and the finger
command: +1 opens, -1 closes). A guide keeps no state: its phase (rise, go round, lower,
push, wait ...) is derived from the observation, so it can be asked for its action at any
stored state under any relabelled goal.

The pushing guides hold still where the goal is already met (within the task's
``SUCCESS_DISTANCE``): with HER the goal of a stored state is often where the object
already is, and a guide that moved then would teach the learner to disturb a solved task.
Where the object rests at its goal, untouched (Push, Slide), that is zero motion with the
fingers kept as they are. PickAndPlace picks the block up even there, which disturbs
nothing and keeps the goal met. Where the gripper itself holds the goal (FetchReach's
grip, a block held at its goal), it is the proportional hold, which asks for nothing at
the goal itself: under zero motion the arm sags about 0.1 mm a step, and out of the goal
in 1 (Reach) and 2 (PickAndPlace) of 200 episodes that stopped just inside it.

Fetch observation layout (gymnasium-robotics ``fetch_env``): grip position 0:3, object
position 3:6, object relative to grip 6:9, finger positions 9:11, object rotation 11:14,
object velocity relative to the grip 14:17, object angular velocity 17:20, grip velocity
20:23 (velocities in m per step), finger velocities 23:25. FetchReach has grip position
0:3 and fingers 3:5 only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

GAIN = 10.0
"""Proportional gain: an error of 10 cm asks for a full-unit (5 cm) step."""
SUCCESS_DISTANCE = 0.05
"""The Fetch tasks' ``distance_threshold``: the goal is met within this (m)."""
SLIDE_GLIDE = 330.0
"""How far (m) the puck glides per (m/step)^2 of speed once let go: friction 0.1 on the
slide table stops it at about 0.98 m/s^2, over 0.04 s steps: 319. Measured over 61 free
glides after the guide's strikes on the test pairs: median 325, quartiles 320 and 374."""
SLIDE_LET_GO = 0.75
"""The share of the glide the puck is given at each strike: short of the goal, so that a
strike that comes out strong stays on the table, and the next one finishes the job."""
SLIDE_SPEED_LIMIT = 0.035
"""The fastest strike asked for (m/step): a little over what the arm gives at the table's
height (about 3 cm a step, less near the end of its reach)."""


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-6)


def _flat_unit(v: np.ndarray) -> np.ndarray:
    """The horizontal part of ``v [B, 2]`` as a unit vector in 3-D (z = 0)."""
    return _unit(np.concatenate([v, np.zeros((len(v), 1))], axis=-1))


def _action(move: np.ndarray, fingers: np.ndarray) -> np.ndarray:
    return np.clip(np.concatenate([GAIN * move, fingers[:, None]], axis=-1), -1.0, 1.0).astype(
        np.float32
    )


def _hold_where_met(
    action: np.ndarray, achieved: np.ndarray, goal: np.ndarray, fingers: np.ndarray
) -> np.ndarray:
    """``action`` with zero motion and ``fingers`` on the rows whose goal is met."""
    met = np.linalg.norm(goal - achieved, axis=-1) < SUCCESS_DISTANCE
    still = np.concatenate([np.zeros((len(action), 3)), fingers[:, None]], axis=-1)
    return np.where(met[:, None], still, action).astype(np.float32)


def reach(obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """Move the grip straight to the goal."""
    return _action(goal - obs[:, 0:3], np.zeros(len(obs)))


def pick_and_place(obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """Over the block, lower with open fingers, close, then carry the block to the goal."""
    grip, block, fingers = obs[:, 0:3], obs[:, 3:6], obs[:, 9:11].sum(axis=-1)
    to_block = block - grip
    dist = np.linalg.norm(to_block, axis=-1)
    xy_dist = np.linalg.norm(to_block[:, :2], axis=-1)
    # Fingers around a 5 cm block read about 0.05 together; open 0.1, closed on nothing ~0.
    holding = (dist < 0.03) & (fingers > 0.03) & (fingers < 0.075)
    at_block = dist < 0.012
    over_block = xy_dist < 0.012
    above = block + np.array([0.0, 0.0, 0.06])
    move = np.where(
        holding[:, None],
        goal - block,
        np.where((at_block | over_block)[:, None], to_block, above - grip),
    )
    finger_cmd = np.where(holding | at_block, -1.0, 1.0)
    # No hold at a met goal (version 3, as version 1): picking a block up where it rests on
    # its goal keeps the goal met (the grip then holds the block there by ``goal - block``)
    # and touches nothing else. Holding still there (version 2) made HER's relabelled goals,
    # four in five at the block itself while the learner has not moved it, teach "do
    # nothing" instead of the grasp: qfilter with it reached 0.05 at 10k against 0.78.
    return _action(move, finger_cmd)


@dataclass(frozen=True)
class Approach:
    """How a pushing guide gets behind an object without touching it on the way.

    The gripper rises to ``hover`` above the object unless its straight path to the
    pushing position stays ``clearance`` from the object, goes round at that height,
    and lowers behind it, so that it never sweeps the object off the table.
    """

    standoff: float
    """From the object's centre to the gripper's when it starts to push (m)."""
    hover: float
    """Height above the object's centre to go round at (m): its top, the fingertips'
    2 cm below the gripper's site, and 2 cm to spare."""
    clearance: float
    """How near (m, horizontally) the gripper's path may pass the object's centre below
    the hover height."""
    align: float
    """Cosine between the push direction and the gripper-to-object line to push at."""
    reach: float
    """Farthest the gripper may be from the object's centre (m) and still push it."""
    height_tol: float
    """How far from the object's height the gripper may be and still push it (m)."""
    xy_tol: float
    """How near the point behind the object the gripper is lowered (m)."""


def _path_passes(start: np.ndarray, end: np.ndarray, point: np.ndarray) -> np.ndarray:
    """The horizontal distance from ``point`` to the segment ``start -> end`` (``[B, 3]``)."""
    seg = end[:, :2] - start[:, :2]
    rel = point[:, :2] - start[:, :2]
    t = np.clip(np.sum(rel * seg, axis=-1) / np.maximum(np.sum(seg * seg, axis=-1), 1e-9), 0, 1)
    return np.linalg.norm(rel - t[:, None] * seg, axis=-1)


def get_behind(
    grip: np.ndarray, obj: np.ndarray, direction: np.ndarray, a: Approach
) -> tuple[np.ndarray, np.ndarray]:
    """Whether the gripper is in pushing position (behind ``obj`` along ``direction``,
    level with it, within reach) and the move that gets it there otherwise.

    Phases, from the observation alone: over the point behind the object, lower onto it;
    at the hover height, or low with a clear path, go there level; else rise first.
    """
    behind = obj - a.standoff * direction
    above_behind = behind + np.array([0.0, 0.0, a.hover])
    over_behind = np.linalg.norm(behind[:, :2] - grip[:, :2], axis=-1) < a.xy_tol
    high = grip[:, 2] > obj[:, 2] + a.hover - 0.01
    clear = _path_passes(grip, behind, obj) > a.clearance
    rise = np.zeros_like(grip)
    rise[:, 2] = obj[:, 2] + a.hover + 0.01 - grip[:, 2]
    approach = np.where(clear[:, None], behind - grip, rise)
    approach = np.where(high[:, None], above_behind - grip, approach)
    approach = np.where(over_behind[:, None], behind - grip, approach)
    to_obj = obj[:, :2] - grip[:, :2]
    aligned = np.sum(_flat_unit(to_obj) * direction, axis=-1) > a.align
    near = np.linalg.norm(to_obj, axis=-1) < a.reach
    level = np.abs(grip[:, 2] - obj[:, 2]) < a.height_tol
    return aligned & near & level, approach


PUSH_APPROACH = Approach(
    standoff=0.06, hover=0.07, clearance=0.055, align=0.9, reach=0.09, height_tol=0.02, xy_tol=0.015
)
"""The block: a 5 cm cube resting with its centre 2.5 cm above the table."""


def push(obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """Get behind the block (seen from the goal) without touching it, lower, then push
    it towards the goal, more slowly as it nears it; hold still once it is there."""
    grip, block = obs[:, 0:3], obs[:, 3:6]
    direction = _flat_unit(goal[:, :2] - block[:, :2])
    pushing, approach = get_behind(grip, block, direction, PUSH_APPROACH)
    # Hold the grip just behind the block's face and step forwards, more slowly as the
    # block nears the goal, so that it stops there instead of overshooting.
    remaining = np.linalg.norm(goal[:, :2] - block[:, :2], axis=-1, keepdims=True)
    push_move = block - 0.045 * direction - grip + direction * np.clip(remaining, 0.0, 0.03)
    push_move[:, 2] = block[:, 2] - grip[:, 2]
    move = np.where(pushing[:, None], push_move, approach)
    closed = -np.ones(len(obs))
    return _hold_where_met(_action(move, closed), block, goal, closed)


SLIDE_APPROACH = Approach(
    standoff=0.05, hover=0.06, clearance=0.05, align=0.95, reach=0.07, height_tol=0.015, xy_tol=0.01
)
"""The puck: 5 cm across, 4 cm high, its centre 2 cm above the table."""


def slide(obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """Get behind the puck without touching it, lower, and strike it towards the goal
    with the speed that lets it glide most of the way; wait while it glides, and strike
    again from where it stops.

    The strike is open loop: the glide varies (the puck spins, the gripper lags behind its
    command) and the arm slows near the end of its reach, so a strike often falls short or
    long, which keeps this guide poor.
    """
    grip, puck = obs[:, 0:3], obs[:, 3:6]
    puck_velocity = obs[:, 14:17] + obs[:, 20:23]
    remaining = np.linalg.norm(goal[:, :2] - puck[:, :2], axis=-1)
    direction = _flat_unit(goal[:, :2] - puck[:, :2])
    in_contact, approach = get_behind(grip, puck, direction, SLIDE_APPROACH)
    wanted = np.minimum(np.sqrt(SLIDE_LET_GO * remaining / SLIDE_GLIDE), SLIDE_SPEED_LIMIT)
    speed = np.sum(puck_velocity[:, :2] * direction[:, :2], axis=-1)
    # Step the grip ahead of where it touches the puck by twice the speed wanted (the
    # mocap moves half the commanded step); once the puck has that speed, stop and let go.
    strike = puck - 0.04 * direction - grip + direction * 2.0 * wanted[:, None]
    strike[:, 2] = puck[:, 2] - grip[:, 2]
    gliding = np.linalg.norm(puck_velocity[:, :2], axis=-1) > 0.002
    let_go = in_contact & (speed >= wanted)
    move = np.where(in_contact[:, None], strike, approach)
    move = np.where((let_go | (gliding & ~in_contact))[:, None], 0.0, move)
    closed = -np.ones(len(obs))
    return _hold_where_met(_action(move, closed), puck, goal, closed)
