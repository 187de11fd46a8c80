"""At-fault collisions, after nuPlan's ``no_ego_at_fault_collisions``.

A collision is the ego's box intersecting another box; each other vehicle counts once (its
first intersecting step), as in nuPlan. highway-env also flags crashes between steps (boxes
that would meet within the next step are marked crashed and pushed apart at once): given
the simulator's crashed flags, those count too, paired and classified geometrically
(:func:`flagged_contacts`). Each collision gets nuPlan's type, tested in this
order (nuPlan's ``_get_collision_type``):

1. ``STOPPED_EGO``: the ego's speed is at most 0.05 m/s;
2. ``STOPPED_TRACK``: the other's speed is at most 0.05 m/s;
3. ``ACTIVE_REAR``: the other's centre is behind the ego (more than 150 degrees off its heading);
4. ``ACTIVE_FRONT``: the ego's front bumper (the segment between its front corners) touches the other box;
5. ``ACTIVE_LATERAL``: anything else.

At fault (nuPlan's ``classify_at_fault_collisions``): ``ACTIVE_FRONT`` and ``STOPPED_TRACK``
always; ``ACTIVE_LATERAL`` only while the ego straddles lanes or is off the drivable area.
So being rear-ended, being hit while stopped, or being side-swiped while keeping one's lane
are not the ego's fault.

Simplifications against nuPlan, all on the side of fewer moving parts: the bearing is taken
from the ego's box centre (nuPlan: its rear axle); "in multiple lanes" is the runner's
``ego_multi_lane`` (the box straddles a lane boundary of its road) instead of nuPlan's
route-object bookkeeping; there are no pedestrians or cyclists in highway-env, so the
categories are vehicles (no at-fault collision allowed) and static objects (one allowed).

The score (nuPlan): 1 with no at-fault collision, else the product over categories of
``max(0, 1 - n / (allowed + 1))``, i.e. 0 after any at-fault vehicle collision and 0.5
after one with a static object.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from .boxes import bearing_angle, box_axes, boxes_overlap

STOPPED_SPEED = 0.05  # m/s: nuPlan's stopped-speed threshold for ego and tracks
BEHIND_ANGLE = np.deg2rad(150.0)  # nuPlan's is_agent_behind tolerance
VEHICLE, OBJECT = 0, 1
MAX_AT_FAULT = {VEHICLE: 0, OBJECT: 1}  # nuPlan: max_violation_threshold_vehicle / _object


class CollisionType(enum.IntEnum):
    STOPPED_EGO = 0
    STOPPED_TRACK = 1
    ACTIVE_FRONT = 2
    ACTIVE_LATERAL = 3
    ACTIVE_REAR = 4


@dataclass(frozen=True)
class Collision:
    step: int
    track: int  # column in the others' arrays
    type: CollisionType
    at_fault: bool
    kind: int = VEHICLE


def overlaps(ego_xy, ego_heading, ego_size, others_xy, others_heading, others_size, others_present) -> np.ndarray:
    """(T, N) bool: the ego's box intersects each present other box at each step."""
    ego_xy, others_xy = np.asarray(ego_xy, np.float64), np.asarray(others_xy, np.float64)
    size = np.asarray(others_size, np.float64)
    hit = boxes_overlap(ego_xy[:, None], np.asarray(ego_heading)[:, None], ego_size[0], ego_size[1],
                        others_xy, others_heading, size[None, :, 0], size[None, :, 1])
    return hit & np.asarray(others_present, bool)


def collision_type(ego_xy, ego_heading, ego_speed, ego_size, other_xy, other_heading, other_speed, other_size) -> CollisionType:
    """nuPlan's classification of one collision (single step, single other box)."""
    if ego_speed <= STOPPED_SPEED:
        return CollisionType.STOPPED_EGO
    if other_speed <= STOPPED_SPEED:
        return CollisionType.STOPPED_TRACK
    if bearing_angle(ego_xy, ego_heading, other_xy) > BEHIND_ANGLE:
        return CollisionType.ACTIVE_REAR
    f, _ = box_axes(ego_heading)
    bumper = np.asarray(ego_xy, np.float64) + f * ego_size[0] / 2  # a zero-length box across the front
    if boxes_overlap(bumper, ego_heading, 0.0, ego_size[1], other_xy, other_heading, other_size[0], other_size[1]):
        return CollisionType.ACTIVE_FRONT
    return CollisionType.ACTIVE_LATERAL


def is_at_fault(kind: CollisionType, ego_multi_lane: bool, ego_off_road: bool) -> bool:
    if kind in (CollisionType.ACTIVE_FRONT, CollisionType.STOPPED_TRACK):
        return True
    return kind == CollisionType.ACTIVE_LATERAL and (ego_multi_lane or ego_off_road)


def _advance(xy, heading, speed, dt):
    h = np.asarray(heading, np.float64)
    return np.asarray(xy, np.float64) + np.asarray(speed, np.float64)[..., None] * dt * np.stack([np.cos(h), np.sin(h)], -1)


def flagged_contacts(ego_xy, ego_heading, ego_speed, ego_size, others_xy, others_heading, others_speed, others_size,
                     others_present, ego_crashed, others_crashed, dt: float = 0.1, slack: float = 0.5) -> list[tuple[int, int]]:
    """(step, column) of crashes the simulator flagged but the recorded boxes never show.

    highway-env marks two vehicles crashed when their boxes would meet within the next step
    and pushes them apart at once, so the recorded states may never overlap. A crash is the
    step ``t`` at which the ego's crashed flag rises; its partners are the vehicles whose flag
    rises at the same step and whose boxes, advanced at constant velocity from step
    ``t - 1`` by one step, come within ``slack`` metres of the ego's.
    """
    ego_crashed = np.asarray(ego_crashed, bool)
    rises = np.flatnonzero(ego_crashed & ~np.r_[False, ego_crashed[:-1]])
    out = []
    size = np.asarray(others_size, np.float64).reshape(-1, 2)
    others_crashed = np.asarray(others_crashed, bool)
    for t in rises:
        before = max(t - 1, 0)
        new = others_crashed[t] & ~(others_crashed[before] if t > 0 else np.zeros_like(others_crashed[t]))
        new &= np.asarray(others_present, bool)[t] & np.asarray(others_present, bool)[before]
        for n in np.flatnonzero(new):
            e = _advance(ego_xy[before], ego_heading[before], ego_speed[before], dt)
            o = _advance(others_xy[before, n], others_heading[before, n], others_speed[before, n], dt)
            if boxes_overlap(e, ego_heading[before], ego_size[0] + 2 * slack, ego_size[1] + 2 * slack,
                             o, others_heading[before, n], size[n, 0], size[n, 1]):
                out.append((int(t), int(n)))
    return out


def find_collisions(ego_xy, ego_heading, ego_speed, ego_size, others_xy, others_heading, others_speed, others_size,
                    others_present, ego_multi_lane=None, ego_off_road=None, others_kind=None,
                    ego_crashed=None, others_crashed=None, dt: float = 0.1) -> list[Collision]:
    """Every collision of the episode, first contact per other vehicle, classified.

    A contact is the boxes overlapping at a recorded step or, given the simulator's crashed
    flags, a crash it flagged between steps (:func:`flagged_contacts`); the latter is
    classified on the constant-velocity contact pose one step after the last recorded one.
    """
    t_steps = len(ego_xy)
    ego_multi_lane = np.zeros(t_steps, bool) if ego_multi_lane is None else np.asarray(ego_multi_lane, bool)
    ego_off_road = np.zeros(t_steps, bool) if ego_off_road is None else np.asarray(ego_off_road, bool)
    ego_size = np.asarray(ego_size, np.float64)
    size = np.asarray(others_size, np.float64).reshape(-1, 2)
    kinds = np.zeros(len(size), np.int64) if others_kind is None else np.asarray(others_kind, np.int64)
    hit = overlaps(ego_xy, ego_heading, ego_size, others_xy, others_heading, size, others_present)
    first = {int(n): (int(np.argmax(hit[:, n])), False) for n in np.flatnonzero(hit.any(axis=0))}
    if ego_crashed is not None and others_crashed is not None:
        for t, n in flagged_contacts(ego_xy, ego_heading, ego_speed, ego_size, others_xy, others_heading, others_speed,
                                     size, others_present, ego_crashed, others_crashed, dt):
            if n not in first or t < first[n][0]:
                first[n] = (t, True)
    out = []
    for n, (t, flagged) in first.items():
        if flagged:  # classify on the contact pose, from the last state before the push apart
            b = max(t - 1, 0)
            e_xy = _advance(ego_xy[b], ego_heading[b], ego_speed[b], dt)
            o_xy = _advance(others_xy[b, n], others_heading[b, n], others_speed[b, n], dt)
            kind = collision_type(e_xy, ego_heading[b], ego_speed[b], ego_size, o_xy, others_heading[b, n], others_speed[b, n], size[n])
        else:
            kind = collision_type(ego_xy[t], ego_heading[t], ego_speed[t], ego_size,
                                  others_xy[t, n], others_heading[t, n], others_speed[t, n], size[n])
        out.append(Collision(t, int(n), kind, is_at_fault(kind, bool(ego_multi_lane[t]), bool(ego_off_road[t])), int(kinds[n])))
    return sorted(out, key=lambda c: (c.step, c.track))


def no_at_fault_collisions_score(collisions: list[Collision]) -> float:
    """nuPlan's multiplier: 1, 0.5 (one static object) or 0 (any vehicle, or two objects)."""
    score = 1.0
    for kind, allowed in MAX_AT_FAULT.items():
        n = sum(1 for c in collisions if c.at_fault and c.kind == kind)
        score *= max(0.0, 1.0 - n / (allowed + 1))
    return score


def at_fault_steps(collisions: list[Collision], num_steps: int) -> np.ndarray:
    """(T,) bool: steps at which an at-fault collision began (nuPlan sets TTC to 0 there)."""
    out = np.zeros(num_steps, bool)
    for c in collisions:
        if c.at_fault:
            out[c.step] = True
    return out
