"""Rover traverses: stops along a path, the rover's pose at each stop, and when it imaged.

The rover frame is the rig models' frame (x forward, y left, z up, as the ISRO NavCam
models show: the left camera at +y, both looking forward and 9.5 degrees down); its
origin sits ROVER_ORIGIN_HEIGHT_M above the ground between the wheels. The pose follows
the ground under the four wheels, as the inclinometer would read it.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime, timedelta, timezone

import numpy as np

from roverpipeline.synth.archive import STATIONS
from roverpipeline.synth.terrain import Terrain

ROVER_ORIGIN_HEIGHT_M = 0.25  # assumed: puts the NavCams about 0.58 m above the ground
WHEEL_X_M, WHEEL_Y_M = 0.35, 0.30  # half wheelbase and half track
MISSION_START = datetime(2023, 8, 23, tzinfo=timezone.utc)
MISSION_DAYS = 10


@dataclass(frozen=True)
class Stop:
    """One imaging stop: pose (site frame), attitude and the left and right exposure times."""

    frame: int
    position: tuple[float, float, float]
    yaw_deg: float
    pitch_deg: float
    roll_deg: float
    left_time: datetime
    right_time: datetime
    mobility_id: int
    station: str

    def rotation(self) -> np.ndarray:
        """site_from_rover rotation: yaw about z, then pitch about y, then roll about x."""
        y, p, r = np.radians([self.yaw_deg, self.pitch_deg, self.roll_deg])
        rz = np.array([[np.cos(y), -np.sin(y), 0], [np.sin(y), np.cos(y), 0], [0, 0, 1]])
        ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
        rx = np.array([[1, 0, 0], [0, np.cos(r), -np.sin(r)], [0, np.sin(r), np.cos(r)]])
        return rz @ ry @ rx


def plan_path(rng: np.random.Generator, frames: int) -> tuple[np.ndarray, np.ndarray]:
    """Stop positions (frames, 2) and headings (radians): 0.6-1.2 m steps, gentle turns, so
    consecutive frames overlap."""
    heading = rng.uniform(0, 2 * np.pi)
    position = rng.uniform(-2.0, 2.0, 2)
    positions, headings = [], []
    for _ in range(frames):
        positions.append(position.copy())
        headings.append(heading)
        heading += np.radians(rng.uniform(-20, 20))
        position = position + rng.uniform(0.6, 1.2) * np.array([np.cos(heading), np.sin(heading)])
    return np.array(positions), np.array(headings)


def plan_track(rng: np.random.Generator, path: np.ndarray, headings: np.ndarray) -> np.ndarray:
    """An older rover track: an arc that crosses the view ahead of the first stop."""
    ahead = path[0] + rng.uniform(3.0, 6.0) * np.array([np.cos(headings[0]), np.sin(headings[0])])
    across = headings[0] + np.pi / 2 + rng.uniform(-0.5, 0.5)
    t = np.linspace(-8, 8, 17)
    bend = rng.uniform(-0.03, 0.03) * t**2
    direction = np.array([np.cos(across), np.sin(across)])
    normal = np.array([-direction[1], direction[0]])
    return ahead + t[:, None] * direction + bend[:, None] * normal


def stops(
    rng: np.random.Generator, terrain: Terrain, path: np.ndarray, headings: np.ndarray, site: int
) -> list[Stop]:
    """The stops of a site's traverse with their poses and exposure times."""
    start = MISSION_START + timedelta(
        days=int(rng.integers(0, MISSION_DAYS)), hours=float(rng.uniform(3, 19))
    )
    station = STATIONS[int(rng.integers(0, len(STATIONS)))]
    result = []
    time = start
    for frame, ((x, y), heading) in enumerate(zip(path, headings)):
        forward = np.array([np.cos(heading), np.sin(heading)])
        left = np.array([-forward[1], forward[0]])
        wheels = {
            (sx, sy): float(
                terrain.height_at(
                    *(np.array([x, y]) + sx * WHEEL_X_M * forward + sy * WHEEL_Y_M * left)
                )
            )
            for sx in (-1, 1)
            for sy in (-1, 1)
        }
        front = (wheels[(1, 1)] + wheels[(1, -1)]) / 2
        back = (wheels[(-1, 1)] + wheels[(-1, -1)]) / 2
        left_side = (wheels[(1, 1)] + wheels[(-1, 1)]) / 2
        right_side = (wheels[(1, -1)] + wheels[(-1, -1)]) / 2
        pitch = -np.degrees(np.arctan2(front - back, 2 * WHEEL_X_M))  # nose up is negative about y
        roll = np.degrees(
            np.arctan2(left_side - right_side, 2 * WHEEL_Y_M)
        )  # left side up is positive
        ground = float(np.mean(list(wheels.values())))
        right_time = time + timedelta(seconds=float(rng.uniform(30.0, 43.0)))
        result.append(
            Stop(
                frame=frame,
                position=(float(x), float(y), ground + ROVER_ORIGIN_HEIGHT_M),
                yaw_deg=float(np.degrees(heading)),
                pitch_deg=float(pitch),
                roll_deg=float(roll),
                left_time=time,
                right_time=right_time,
                mobility_id=1 + 3 * site + frame // 2,
                station=station,
            )
        )
        time = right_time + timedelta(minutes=float(rng.uniform(4.0, 15.0)))
    return result
