"""The side-by-side replay of a pair in one top-down viser scene.

Both segments are drawn in the arena frame, the left one shifted by ``-OFFSET`` and the
right one by ``+OFFSET`` along x. For each: the arena's bounds, the robot as a disc with its
heading and its field-of-view wedge, every human as a disc coloured by whether the robot
sees it (green: in view, grey: not), heading ticks, the robot's trail, its goal, a red robot
and a red ring where it touches a human, and an orange ring (the comfort zone) while a human
is too close.

Rendering is batched: the humans of both segments are one batched mesh, the robots another,
the wedges and rings two more, the headings and trails one line-segment node each. A frame
is one :meth:`PairScene.draw` inside ``client.atomic()``: a handful of array updates that the
browser applies together. Positions and headings are interpolated between steps, so the
replay is smooth at the playback thread's rate.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from envsim.record import RaterStep

__all__ = ["OFFSET", "ARENA", "COLOURS", "Track", "PairScene", "camera_for", "reset_camera"]

#: The arena drawn behind each segment (the fapl preset's 22 m x 20 m, centred).
ARENA = (-11.0, 11.0, -10.0, 10.0)
#: Half the distance between the two arenas' centres, m.
OFFSET = 12.0
COMFORT_MARGIN = 0.3  # the paper's discomfort margin, m (envsim FaplConfig.discomfort_margin)
WEDGE_LENGTH = 4.0
LIGHT = 3.0  # how far the field-of-view wedge reaches, m

COLOURS = {
    "robot": (31, 119, 180),
    "robot_hit": (214, 39, 40),
    "human_seen": (44, 160, 44),
    "human_unseen": (150, 150, 150),
    "goal": (255, 170, 0),
    "fov": (255, 221, 87),
    "comfort": (255, 127, 14),
    "collision": (214, 39, 40),
    "bounds": (90, 90, 90),
    "trail": (31, 119, 180),
    "heading": (20, 20, 20),
}


def _disc(segments: int = 24) -> tuple[np.ndarray, np.ndarray]:
    """A unit disc in the xy plane (triangle fan), faces wound to face +z."""
    angles = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    verts = np.zeros((segments + 1, 3), np.float32)
    verts[1:, 0], verts[1:, 1] = np.cos(angles), np.sin(angles)
    faces = np.array([[0, 1 + i, 1 + (i + 1) % segments] for i in range(segments)], np.uint32)
    return verts, faces


def _ring(inner: float, segments: int = 32) -> tuple[np.ndarray, np.ndarray]:
    """An annulus of outer radius 1 and inner radius ``inner``."""
    a = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    outer = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], 1)
    verts = np.concatenate([outer, outer * [inner, inner, 0]]).astype(np.float32)
    faces = []
    for i in range(segments):
        j = (i + 1) % segments
        faces += [[i, j, segments + i], [j, segments + j, segments + i]]
    return verts, np.array(faces, np.uint32)


def _wedge(fov: float, segments: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """A circular sector of radius 1 and angle ``fov`` centred on +x (triangle fan)."""
    a = np.linspace(-fov / 2, fov / 2, segments + 1)
    verts = np.zeros((segments + 2, 3), np.float32)
    verts[1:, 0], verts[1:, 1] = np.cos(a), np.sin(a)
    faces = np.array([[0, 1 + i, 2 + i] for i in range(segments)], np.uint32)
    return verts, faces


def _yaw(angles: np.ndarray) -> np.ndarray:
    """Quaternions (wxyz) of rotations by ``angles`` about +z, shape (n, 4)."""
    half = np.asarray(angles, np.float64) / 2
    out = np.zeros((half.size, 4), np.float32)
    out[:, 0], out[:, 3] = np.cos(half), np.sin(half)
    return out


@dataclass(frozen=True)
class Track:
    """One segment's steps as arrays (T steps, N humans), shifted to where it is drawn."""

    t: np.ndarray  # (T,) s from the segment's first step
    robot: np.ndarray  # (T, 2) m
    heading: np.ndarray  # (T,) rad
    radius: float
    fov: float
    goal: np.ndarray  # (2,)
    humans: np.ndarray  # (T, N, 2)
    human_heading: np.ndarray  # (T, N)
    human_radius: np.ndarray  # (T, N)
    visible: np.ndarray  # (T, N) bool
    collision: np.ndarray  # (T,) bool
    discomfort: np.ndarray  # (T,) bool

    @classmethod
    def of(cls, steps: Sequence[RaterStep], dx: float) -> Track:
        if not steps:
            raise ValueError("a segment to replay needs at least one step")
        shift = np.array([dx, 0.0])
        n = len(steps[0])
        t0 = steps[0].t
        return cls(
            t=np.array([s.t - t0 for s in steps]),
            robot=np.array([s.robot_position for s in steps]) + shift,
            heading=np.array([s.robot_heading for s in steps]),
            radius=steps[0].robot_radius,
            fov=steps[0].fov,
            goal=np.array(steps[0].goal) + shift,
            humans=np.array([s.human_position for s in steps]).reshape(len(steps), n, 2) + shift,
            human_heading=np.array([s.human_heading for s in steps]).reshape(len(steps), n),
            human_radius=np.array([s.human_radius for s in steps]).reshape(len(steps), n),
            visible=np.array([s.human_visible for s in steps], bool).reshape(len(steps), n),
            collision=np.array([s.collision for s in steps], bool),
            discomfort=np.array([s.discomfort for s in steps], bool),
        )

    @property
    def duration(self) -> float:
        return float(self.t[-1])

    @property
    def n_humans(self) -> int:
        return self.humans.shape[1]

    def at(self, tau: float) -> tuple[int, float]:
        """The step k at replay time ``tau`` and the fraction towards step k+1."""
        k = int(np.searchsorted(self.t, tau, side="right") - 1)
        k = min(max(k, 0), len(self.t) - 1)
        if k + 1 >= len(self.t):
            return k, 0.0
        span = self.t[k + 1] - self.t[k]
        return k, float(min(max((tau - self.t[k]) / span, 0.0), 1.0))


def _lerp_angle(a: np.ndarray, b: np.ndarray, f: float) -> np.ndarray:
    d = (b - a + np.pi) % (2 * np.pi) - np.pi
    return a + f * d


def camera_for(aspect: float, fov_y: float = math.radians(50)) -> tuple[float, float, float]:
    """A camera position above the scene's centre that shows both arenas whole."""
    width = 2 * (OFFSET + ARENA[1]) + 2.0
    height = (ARENA[3] - ARENA[2]) + 4.0
    half_h = max(height / 2, width / 2 / max(aspect, 0.1))
    return (0.0, -0.001, half_h / math.tan(fov_y / 2))


def reset_camera(client, aspect: float = 16 / 9) -> None:
    """Look straight down on both arenas (the view a tab starts with)."""
    client.camera.position = camera_for(aspect)
    client.camera.look_at = (0.0, 0.0, 0.0)
    client.camera.up_direction = (0.0, 1.0, 0.0)


class PairScene:
    """The nodes of one client's replay (built once per client, refilled per pair).

    ``offsets``: x shift of each side's arena (two for a pair, one for the live drive);
    ``labels``: the text above each arena; ``prefix``: the scene-tree folder of it all,
    whose visibility :meth:`set_visible` toggles.
    """

    def __init__(
        self,
        scene,
        *,
        prefix: str = "/pair",
        offsets: tuple[float, ...] = (-OFFSET, OFFSET),
        labels: tuple[str, ...] = ("Left", "Right"),
    ) -> None:
        self.scene = scene
        self.prefix = prefix
        self.offsets = offsets
        self.tracks: tuple[Track, ...] | None = None
        self._humans = None
        self._n_humans = -1
        self._fov = None
        self._wedge_fov: float | None = None
        self._root = scene.add_frame(prefix, show_axes=False)
        # Flat colours as in a map: no environment reflections, one even ambient light
        # (lit from above, the top-down discs would otherwise wash out to white).
        scene.configure_environment_map(None)
        scene.configure_default_lights(enabled=False)
        scene.add_light_ambient("/light", intensity=LIGHT)
        x0, x1, y0, y1 = ARENA
        m = len(offsets)
        for i, (dx, text) in enumerate(zip(offsets, labels, strict=True)):
            corners = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]]) + [dx, 0]
            segs = np.stack([corners, np.roll(corners, -1, 0)], 1)
            scene.add_line_segments(
                f"{prefix}/arena{i}/bounds",
                points=np.concatenate([segs, np.zeros((4, 2, 1))], 2).astype(np.float32),
                colors=COLOURS["bounds"],
                thickness=2.0,
                thickness_units="screen",
            )
            scene.add_label(f"{prefix}/arena{i}/label", text, position=(dx, y1 + 0.8, 0.0))
        self._flat = dict(lod="off", cast_shadow=False, receive_shadow=False, flat_shading=True)
        disc, ring, goal_ring = _disc(), _ring(0.82), _ring(0.45)
        zeros = np.zeros(m, np.float32)
        self._robots = self._batched("robots", disc, m, COLOURS["robot"])
        self._goals = self._batched(
            "goals", goal_ring, m, COLOURS["goal"], batched_scales=np.full(m, 0.45, np.float32)
        )
        self._comfort = self._batched(
            "comfort", ring, m, COLOURS["comfort"], batched_opacities=zeros
        )
        self._hits = self._batched(
            "collisions", ring, m, COLOURS["collision"], batched_opacities=zeros
        )
        self._headings = scene.add_line_segments(
            f"{prefix}/headings",
            points=np.zeros((1, 2, 3), np.float32),
            colors=COLOURS["heading"],
            thickness=2.0,
            thickness_units="screen",
        )
        self._trails = scene.add_line_segments(
            f"{prefix}/trails",
            points=np.zeros((1, 2, 3), np.float32),
            colors=COLOURS["trail"],
            thickness=1.5,
            thickness_units="screen",
        )
        self.set_visible(False)

    def _batched(self, name: str, mesh, n: int, colour, **kw):
        """A batched mesh of ``n`` flat instances of ``mesh`` (vertices, faces) at the origin."""
        ident = np.tile(np.array([1, 0, 0, 0], np.float32), (n, 1))
        return self.scene.add_batched_meshes_simple(
            f"{self.prefix}/{name}",
            mesh[0],
            mesh[1],
            ident,
            np.zeros((n, 3), np.float32),
            batched_colors=colour,
            **self._flat,
            **kw,
        )

    def set_visible(self, visible: bool) -> None:
        self._root.visible = visible

    # -- per pair -------------------------------------------------------------------------

    def show(self, *sides: Sequence[RaterStep]) -> float:
        """Load a pair (each side's steps, in display order) or the live drive's steps so
        far; returns the replay's duration in s. Visibility is the caller's (set_visible)."""
        if len(sides) != len(self.offsets):
            raise ValueError(f"expected {len(self.offsets)} segments to show, got {len(sides)}")
        tracks = tuple(Track.of(steps, dx) for steps, dx in zip(sides, self.offsets, strict=True))
        self.tracks = tracks
        n = sum(t.n_humans for t in tracks)
        m = len(tracks)
        if n != self._n_humans:  # the instance count is fixed per mesh: rebuild it
            if self._humans is not None:
                self._humans.remove()
            self._humans = self._batched("humans", _disc(), n, COLOURS["human_seen"])
            self._n_humans = n
        fov = tracks[0].fov
        if fov != self._wedge_fov:
            if self._fov is not None:
                self._fov.remove()
            v, f = _wedge(fov)
            self._fov = self._batched(
                "fov",
                (v, f),
                m,
                COLOURS["fov"],
                batched_scales=np.full(m, WEDGE_LENGTH, np.float32),
                opacity=0.45,
            )
            self._wedge_fov = fov
        self._goals.batched_positions = np.array([[*t.goal, 0.005] for t in tracks], np.float32)
        radii = np.array([t.radius for t in tracks], np.float32)
        self._robots.batched_scales = radii
        self._hits.batched_scales = radii + 0.12
        self._comfort.batched_scales = radii + COMFORT_MARGIN
        self.draw(0.0)
        return max(t.duration for t in tracks)

    def draw(self, tau: float) -> None:
        """Draw replay time ``tau`` (s); call inside ``client.atomic()``."""
        assert self.tracks is not None, "show() a pair first"
        m = len(self.tracks)
        robots = np.zeros((m, 3), np.float32)
        headings = np.zeros(m)
        hit = np.zeros(m, bool)
        close = np.zeros(m, bool)
        hpos, hcol, hscale, ticks, trails = [], [], [], [], []
        for i, tr in enumerate(self.tracks):
            k, f = tr.at(tau)
            k1 = min(k + 1, len(tr.t) - 1)
            p = tr.robot[k] + f * (tr.robot[k1] - tr.robot[k])
            h = float(_lerp_angle(tr.heading[k], tr.heading[k1], f))
            robots[i, :2], headings[i] = p, h
            hit[i], close[i] = tr.collision[k], tr.discomfort[k]
            hp = tr.humans[k] + f * (tr.humans[k1] - tr.humans[k])
            hh = _lerp_angle(tr.human_heading[k], tr.human_heading[k1], f)
            hr = tr.human_radius[k]
            hpos.append(hp)
            hcol.append(
                np.where(tr.visible[k][:, None], COLOURS["human_seen"], COLOURS["human_unseen"])
            )
            hscale.append(hr)
            ends = np.stack(
                [hp, hp + (hr + 0.15)[:, None] * np.stack([np.cos(hh), np.sin(hh)], 1)], 1
            )
            ticks.append(ends)
            ticks.append(
                np.array([[p, p + (tr.radius + 0.25) * np.array([math.cos(h), math.sin(h)])]])
            )
            path = np.concatenate([tr.robot[: k + 1], p[None]], 0)
            trails.append(np.stack([path[:-1], path[1:]], 1))
        self._robots.batched_positions = robots + [0, 0, 0.03]
        self._robots.batched_colors = np.where(
            hit[:, None], COLOURS["robot_hit"], COLOURS["robot"]
        ).astype(np.uint8)
        self._fov.batched_positions = robots + [0, 0, 0.015]
        self._fov.batched_wxyzs = _yaw(headings)
        self._comfort.batched_positions = robots + [0, 0, 0.01]
        self._comfort.batched_opacities = close.astype(np.float32)
        self._hits.batched_positions = robots + [0, 0, 0.04]
        self._hits.batched_opacities = hit.astype(np.float32)
        if self._n_humans:
            pos = np.concatenate(hpos, 0)
            self._humans.batched_positions = np.concatenate(
                [pos, np.full((len(pos), 1), 0.02)], 1
            ).astype(np.float32)
            self._humans.batched_colors = np.concatenate(hcol, 0).astype(np.uint8)
            self._humans.batched_scales = np.concatenate(hscale, 0).astype(np.float32)
        self._headings.points = _flat3(np.concatenate(ticks, 0), 0.06)
        trail = np.concatenate(trails, 0)
        self._trails.points = _flat3(trail if len(trail) else np.zeros((1, 2, 2)), 0.0)


def _flat3(segments: np.ndarray, z: float) -> np.ndarray:
    """(M, 2, 2) segments in the plane → (M, 2, 3) at height ``z``."""
    out = np.full((*segments.shape[:2], 3), z, np.float32)
    out[..., :2] = segments
    return out
