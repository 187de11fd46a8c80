"""Plane geometry for generated road layouts: poses, straight and circular pieces, and the
curves that join two poses with a continuous heading.

Everything is in highway-env's world frame: x to the right, y down the screen. A heading
``h`` points along (cos h, sin h); (-sin h, cos h) is the driver's right, and a right turn
increases the heading (highway-env's ``CircularLane(clockwise=True)``). Roads are built
from two kinds of piece only, because those are the lanes highway-env (and bevenv's road
sampling) handle exactly and cheaply: :class:`Straight` and :class:`Arc`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from highway_env.road.lane import AbstractLane, CircularLane, StraightLane

TAU = 2.0 * np.pi
_EPS = 1e-9


def unit(heading: float) -> np.ndarray:
    return np.array([np.cos(heading), np.sin(heading)])


def right_of(heading: float) -> np.ndarray:
    """The driver's right for a vehicle heading ``heading``."""
    return np.array([-np.sin(heading), np.cos(heading)])


def wrap(angle: float) -> float:
    """Angle in [-pi, pi)."""
    return float((angle + np.pi) % TAU - np.pi)


@dataclass(frozen=True)
class Pose:
    xy: np.ndarray
    heading: float

    def advance(self, distance: float) -> "Pose":
        return Pose(self.xy + distance * unit(self.heading), self.heading)

    def shifted(self, lateral: float) -> "Pose":
        """The same heading, ``lateral`` metres to the driver's right."""
        return Pose(self.xy + lateral * right_of(self.heading), self.heading)

    def reversed(self) -> "Pose":
        return Pose(self.xy, wrap(self.heading + np.pi))


@dataclass(frozen=True)
class Straight:
    start: np.ndarray
    end: np.ndarray

    @property
    def length(self) -> float:
        return float(np.linalg.norm(self.end - self.start))

    @property
    def heading(self) -> float:
        d = self.end - self.start
        return float(np.arctan2(d[1], d[0]))

    def start_pose(self) -> Pose:
        return Pose(self.start, self.heading)

    def end_pose(self) -> Pose:
        return Pose(self.end, self.heading)

    def lane(self, offset: float, **kwargs) -> AbstractLane:
        """The lane ``offset`` metres to the right of this piece, driven along it."""
        side = right_of(self.heading) * offset
        return StraightLane(self.start + side, self.end + side, **kwargs)

    def reversed(self) -> "Straight":
        return Straight(self.end, self.start)

    def split(self, distances: list[float]) -> list["Straight"]:
        """Cut at the given distances from the start (increasing, inside the piece)."""
        d = unit(self.heading)
        points = [self.start] + [self.start + s * d for s in distances] + [self.end]
        return [Straight(a, b) for a, b in zip(points[:-1], points[1:])]


@dataclass(frozen=True)
class Arc:
    center: np.ndarray
    radius: float
    start_phase: float
    end_phase: float
    clockwise: bool  # True: a right turn (heading increases)

    @property
    def sign(self) -> float:
        return 1.0 if self.clockwise else -1.0

    @property
    def sweep(self) -> float:
        return abs(self.end_phase - self.start_phase)

    @property
    def length(self) -> float:
        return self.radius * self.sweep

    def _pose_at_phase(self, phase: float) -> Pose:
        return Pose(self.center + self.radius * unit(phase), wrap(phase + self.sign * np.pi / 2))

    def start_pose(self) -> Pose:
        return self._pose_at_phase(self.start_phase)

    def end_pose(self) -> Pose:
        return self._pose_at_phase(self.end_phase)

    def lane(self, offset: float, **kwargs) -> AbstractLane:
        """The lane ``offset`` metres to the right of this piece, driven along it."""
        return CircularLane(self.center, self.radius - offset * self.sign, self.start_phase, self.end_phase,
                            clockwise=self.clockwise, **kwargs)

    def reversed(self) -> "Arc":
        return Arc(self.center, self.radius, self.end_phase, self.start_phase, not self.clockwise)

    def split(self, distances: list[float]) -> list["Arc"]:
        """Cut at the given arc lengths from the start (increasing, inside the piece)."""
        phases = [self.start_phase] + [self.start_phase + self.sign * s / self.radius for s in distances] + [self.end_phase]
        return [Arc(self.center, self.radius, a, b, self.clockwise) for a, b in zip(phases[:-1], phases[1:])]


Piece = Straight | Arc


def turn(pose: Pose, radius: float, angle: float) -> Arc:
    """The arc that starts at ``pose`` and turns by ``angle`` (positive: right)."""
    clockwise = angle > 0
    center = pose.xy + (radius if clockwise else -radius) * right_of(pose.heading)
    start = float(np.arctan2(*(pose.xy - center)[::-1]))
    return Arc(center, radius, start, start + angle, clockwise)


def arc_to_point(pose: Pose, target: np.ndarray) -> Piece:
    """The circular arc (or straight) leaving ``pose`` tangentially and ending at ``target``."""
    chord = np.asarray(target, float) - pose.xy
    lateral = float(chord @ right_of(pose.heading))
    along = float(chord @ unit(pose.heading))
    if abs(lateral) < 1e-6 * max(1.0, abs(along)):
        return Straight(pose.xy, np.asarray(target, float))
    signed_radius = float(chord @ chord) / (2.0 * lateral)  # > 0: centre on the right
    angle = 2.0 * np.arctan2(lateral, along)  # heading change: twice the chord's angle
    return turn(pose, abs(signed_radius), angle)


def fillet(start: Pose, end: Pose, min_radius: float) -> list[Piece] | None:
    """Straight, arc, straight from ``start`` to ``end``, if the two heading lines meet ahead
    of ``start`` and behind ``end`` with room for an arc of at least ``min_radius``."""
    angle = wrap(end.heading - start.heading)
    if abs(angle) < np.radians(2.0) or abs(angle) > np.radians(170.0):
        return None
    d0, d1 = unit(start.heading), unit(end.heading)
    # start + a d0 = end - b d1
    a, b = np.linalg.solve(np.column_stack([d0, d1]), end.xy - start.xy)
    if a <= 0 or b <= 0:
        return None
    tangent = min(a, b)
    radius = tangent / np.tan(abs(angle) / 2.0)
    if radius < min_radius:
        return None
    pieces: list[Piece] = []
    if a - tangent > 1e-3:
        pieces.append(Straight(start.xy, start.xy + (a - tangent) * d0))
    arc = turn(Pose(start.xy + (a - tangent) * d0, start.heading), radius, angle)
    pieces.append(arc)
    if b - tangent > 1e-3:
        pieces.append(Straight(arc.end_pose().xy, end.xy))
    return pieces


def biarc(start: Pose, end: Pose) -> list[Piece]:
    """Two arcs (either may be straight) joining any two poses with a continuous heading:
    the fallback where a fillet does not fit (near-straight moves with a lateral offset)."""
    t0, t1 = unit(start.heading), unit(end.heading)
    v = end.xy - start.xy
    t = t0 + t1
    denom = 2.0 * (1.0 - float(t0 @ t1))
    vt = float(v @ t)
    if denom < _EPS:  # parallel headings
        d = float(v @ v) / max(4.0 * float(v @ t0), _EPS)
    else:
        d = (-vt + np.sqrt(vt * vt + denom * float(v @ v))) / denom
    joint = 0.5 * (start.xy + d * t0 + end.xy - d * t1)
    first = arc_to_point(start, joint)
    second = arc_to_point(first.end_pose(), end.xy)
    return [first, second]


def connect(start: Pose, end: Pose, min_radius: float) -> list[Piece]:
    if np.linalg.norm(end.xy - start.xy) < _EPS:
        raise ValueError("cannot connect a pose to itself")
    straight = Straight(start.xy, end.xy)
    if abs(wrap(straight.heading - start.heading)) < 1e-6 and abs(wrap(end.heading - start.heading)) < 1e-6:
        return [straight]
    return fillet(start, end, min_radius) or biarc(start, end)


def dubins(start: Pose, end: Pose, radii: tuple[float, float]) -> list[Piece] | None:
    """The shortest arc-straight-arc path from ``start`` to ``end`` with the given turning
    radii (one per arc), or None. Zero-length parts are left out."""
    best, best_length = None, np.inf
    for first_right in (True, False):
        for last_right in (True, False):
            pieces = _csc(start, end, radii, first_right, last_right)
            if pieces is not None:
                length = sum(p.length for p in pieces)
                if length < best_length:
                    best, best_length = pieces, length
    return best


def _csc(start: Pose, end: Pose, radii, first_right: bool, last_right: bool) -> list[Piece] | None:
    r0 = radii[0] if first_right else -radii[0]  # signed: centre at pose + r * right
    r1 = radii[1] if last_right else -radii[1]
    c0 = start.xy + r0 * right_of(start.heading)
    c1 = end.xy + r1 * right_of(end.heading)
    gap, delta = c1 - c0, r1 - r0
    sq = float(gap @ gap) - delta * delta
    if sq < 0:
        return None
    straight = np.sqrt(sq)
    # gap = straight * u + delta * right(u), solved for the unit direction u of the straight.
    u = (straight * gap + delta * np.array([gap[1], -gap[0]])) / float(gap @ gap)
    heading = float(np.arctan2(u[1], u[0]))
    t0 = c0 - r0 * right_of(heading)
    t1 = c1 - r1 * right_of(heading)
    a0 = _turn_angle(start.heading, heading, first_right)
    a1 = _turn_angle(heading, end.heading, last_right)
    pieces: list[Piece] = []
    if abs(a0) > 1e-6:
        pieces.append(turn(start, radii[0], a0))
    if straight > 1e-3:
        pieces.append(Straight(t0, t1))
    if abs(a1) > 1e-6:
        pieces.append(turn(Pose(t1, heading), radii[1], a1))
    return pieces or None


def _turn_angle(h0: float, h1: float, right: bool) -> float:
    """Heading change from h0 to h1 turning only right (>= 0) or only left (<= 0)."""
    a = (h1 - h0) % TAU
    if a > TAU - 1e-9:
        a = 0.0
    return a if right else -((TAU - a) % TAU)


def ring_tangent(line: Pose, center: np.ndarray, ring_radius: float, radius: float, entering: bool) -> tuple[Pose, Pose] | None:
    """A right-turn arc of ``radius`` touching the line through ``line`` (along its heading)
    and, from outside, the circle (``center``, ``ring_radius``) that traffic circles
    counter-clockwise on screen (highway-env's roundabout sense).

    Entering: the arc leaves the line and joins the ring; leaving: it leaves the ring and
    joins the line. Returns (pose on the line, pose on the ring), both in the direction of
    travel, or None where no such arc exists."""
    d, n = unit(line.heading), right_of(line.heading)
    q = line.xy + radius * n - center
    qd = float(q @ d)
    disc = qd * qd - float(q @ q) + (ring_radius + radius) ** 2
    if disc < 0:
        return None
    s = -qd - np.sqrt(disc) if entering else -qd + np.sqrt(disc)
    foot = line.xy + s * d
    arc_center = foot + radius * n
    touch = center + ring_radius * (arc_center - center) / np.linalg.norm(arc_center - center)
    phase = float(np.arctan2(*(touch - center)[::-1]))
    ring_heading = wrap(phase - np.pi / 2)  # counter-clockwise on screen
    return Pose(foot, line.heading), Pose(touch, ring_heading)
