"""Guides for the Fetch tasks: proportional controllers with conditional logic.

Each guide is a pure, batched function of ``(obs [B, 25 or 10], goal [B, 3])`` to actions
``[B, 4]`` in ``[-1, 1]`` (Cartesian gripper motion, 5 cm per unit, and the finger
command: +1 opens, -1 closes). A guide keeps no state: its phase (move over the block,
lower, grip, carry ...) is derived from the observation, so it can be asked for its
action at any stored state under any relabelled goal.

Fetch observation layout (gymnasium-robotics ``fetch_env``): grip position 0:3, object
position 3:6, object relative to grip 6:9, finger positions 9:11, then rotations and
velocities. FetchReach has grip position 0:3 and fingers 3:5 only.
"""

from __future__ import annotations

import numpy as np

GAIN = 10.0
SLIDE_STRENGTH = 0.35
"""Strike strength: metres of commanded motion per metre still to go."""
SLIDE_CARRY_UNTIL = 0.3
"""Push the puck along until it is this close to the goal (m), then strike."""
"""Proportional gain: an error of 10 cm asks for a full-unit (5 cm) step."""


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-6)


def _action(move: np.ndarray, fingers: np.ndarray) -> np.ndarray:
    return np.clip(np.concatenate([GAIN * move, fingers[:, None]], axis=-1), -1.0, 1.0).astype(
        np.float32
    )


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
    return _action(move, finger_cmd)


def _flat_unit(v: np.ndarray) -> np.ndarray:
    """The horizontal part of ``v [B, 2]`` as a unit vector in 3-D (z = 0)."""
    return _unit(np.concatenate([v, np.zeros((len(v), 1))], axis=-1))


def _get_behind(
    grip: np.ndarray,
    obj: np.ndarray,
    direction: np.ndarray,
    *,
    standoff: float,
    hover: float,
    align: float,
    reach: float,
    height_tol: float,
    xy_tol: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Approach the point ``standoff`` behind ``obj`` (seen along ``direction``) from
    ``hover`` above, so that the gripper never knocks the object on its way round.

    Returns whether the grip is in pushing position (behind the object, level with it,
    within ``reach``) and the move that gets it there otherwise.
    """
    behind = obj - standoff * direction
    to_behind = behind - grip
    over_behind = np.linalg.norm(to_behind[:, :2], axis=-1) < xy_tol
    approach = np.where(
        over_behind[:, None], to_behind, behind + np.array([0.0, 0.0, hover]) - grip
    )
    aligned = np.sum(_flat_unit(obj[:, :2] - grip[:, :2]) * direction, axis=-1) > align
    near = np.linalg.norm(obj[:, :2] - grip[:, :2], axis=-1) < reach
    level = np.abs(grip[:, 2] - obj[:, 2]) < height_tol
    return aligned & near & level, approach


def push(obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """Get behind the block (seen from the goal), lower, then push it towards the goal."""
    grip, block = obs[:, 0:3], obs[:, 3:6]
    direction = _flat_unit(goal[:, :2] - block[:, :2])
    pushing, approach = _get_behind(
        grip,
        block,
        direction,
        standoff=0.06,
        hover=0.05,
        align=0.9,
        reach=0.09,
        height_tol=0.02,
        xy_tol=0.015,
    )
    # Hold the grip just behind the block's face and step forwards, more slowly as the
    # block nears the goal, so that it stops there instead of overshooting.
    remaining = np.linalg.norm(goal[:, :2] - block[:, :2], axis=-1, keepdims=True)
    push_move = block - 0.045 * direction - grip + direction * np.clip(remaining, 0.0, 0.03)
    push_move[:, 2] = block[:, 2] - grip[:, 2]
    move = np.where(pushing[:, None], push_move, approach)
    return _action(move, -np.ones(len(obs)))


def slide(obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """Get behind the puck and push it along; within reach of the goal, strike it there.

    The puck slides on after contact, so the strike's strength grows with the distance
    still to go; friction varies along the table, which is what makes this guide poor.
    """
    grip, puck = obs[:, 0:3], obs[:, 3:6]
    remaining = np.linalg.norm(goal[:, :2] - puck[:, :2], axis=-1, keepdims=True)
    direction = _flat_unit(goal[:, :2] - puck[:, :2])
    in_contact, approach = _get_behind(
        grip,
        puck,
        direction,
        standoff=0.05,
        hover=0.04,
        align=0.95,
        reach=0.07,
        height_tol=0.015,
        xy_tol=0.01,
    )
    carry = puck - 0.04 * direction - grip + direction * 0.02
    strike = direction * np.clip(remaining * SLIDE_STRENGTH, 0.01, 0.1)
    forward = np.where(remaining > SLIDE_CARRY_UNTIL, carry, strike)
    forward[:, 2] = puck[:, 2] - grip[:, 2]
    move = np.where(in_contact[:, None], forward, approach)
    return _action(move, -np.ones(len(obs)))
