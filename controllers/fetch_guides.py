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


def push(obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """Get behind the block (seen from the goal), lower, then push it towards the goal."""
    grip, block = obs[:, 0:3], obs[:, 3:6]
    direction = _unit(np.concatenate([goal[:, :2] - block[:, :2], np.zeros((len(obs), 1))], -1))
    behind = block - 0.06 * direction
    to_behind = behind - grip
    behind_xy = np.linalg.norm(to_behind[:, :2], axis=-1)
    grip_to_block = _unit(np.concatenate([block[:, :2] - grip[:, :2], np.zeros((len(obs), 1))], -1))
    aligned = np.sum(grip_to_block * direction, axis=-1) > 0.9
    near = np.linalg.norm(block[:, :2] - grip[:, :2], axis=-1) < 0.09
    low = np.abs(grip[:, 2] - block[:, 2]) < 0.02
    pushing = aligned & near & low
    # Approach from above, so that the gripper never knocks the block on its way round.
    hover = behind + np.array([0.0, 0.0, 0.05])
    approach = np.where((behind_xy < 0.015)[:, None], to_behind, hover - grip)
    # Hold the grip just behind the block's face and step forwards, more slowly as the
    # block nears the goal, so that it stops there instead of overshooting.
    remaining = np.linalg.norm(goal[:, :2] - block[:, :2], axis=-1, keepdims=True)
    contact = block - 0.045 * direction
    push_move = contact - grip + direction * np.clip(remaining, 0.0, 0.03)
    push_move[:, 2] = block[:, 2] - grip[:, 2]
    move = np.where(pushing[:, None], push_move, approach)
    return _action(move, -np.ones(len(obs)))


def slide(obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """Get behind the puck and push it along; within reach of the goal, strike it there.

    The puck slides on after contact, so the strike's strength grows with the distance
    still to go; friction varies along the table, which is what makes this guide poor.
    """
    grip, puck = obs[:, 0:3], obs[:, 3:6]
    offset = goal[:, :2] - puck[:, :2]
    remaining = np.linalg.norm(offset, axis=-1, keepdims=True)
    direction = _unit(np.concatenate([offset, np.zeros((len(obs), 1))], -1))
    behind = puck - 0.05 * direction
    to_behind = behind - grip
    behind_xy = np.linalg.norm(to_behind[:, :2], axis=-1)
    grip_to_puck = _unit(np.concatenate([puck[:, :2] - grip[:, :2], np.zeros((len(obs), 1))], -1))
    aligned = np.sum(grip_to_puck * direction, axis=-1) > 0.95
    near = np.linalg.norm(puck[:, :2] - grip[:, :2], axis=-1) < 0.07
    low = np.abs(grip[:, 2] - puck[:, 2]) < 0.015
    in_contact = aligned & near & low
    hover = behind + np.array([0.0, 0.0, 0.04])
    approach = np.where((behind_xy < 0.01)[:, None], to_behind, hover - grip)
    contact = puck - 0.04 * direction
    carry = contact - grip + direction * 0.02
    strike = direction * np.clip(remaining * SLIDE_STRENGTH, 0.01, 0.1)
    forward = np.where(remaining > SLIDE_CARRY_UNTIL, carry, strike)
    forward[:, 2] = puck[:, 2] - grip[:, 2]
    move = np.where(in_contact[:, None], forward, approach)
    return _action(move, -np.ones(len(obs)))


FETCH_GUIDES = {
    "FetchReach": reach,
    "FetchPush": push,
    "FetchSlide": slide,
    "FetchPickAndPlace": pick_and_place,
}
