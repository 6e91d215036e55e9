"""The simulated scene: geometry constants, parameter defaults and checks, result types
(see :mod:`tracelab.synth.simulate`)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from tracelab.data.detections import Detections
from tracelab.errors import UsageError

__all__ = ["LANE", "BOX", "ARMS", "TURNS", "SIDE_STREET_X", "SIDE_BOX", "DEFAULTS", "REALISTIC_DEFAULTS",
           "REALISTIC_SINGLE_LANE_HEADWAY", "movement_names", "SimTruth", "SimResult", "check_params"]

LANE = 3.5  #: lane width [m]
BOX = 7.0  #: half-size of the junction box [m]; the stop lines are at its edges
ARMS = ("S", "E", "N", "W")  #: arms in counter-clockwise order, S = 0 rad rotation
TURNS = ("left", "straight", "right")
SIDE_STREET_X = 28.0  #: x [m] of the side street's centreline (realistic mode)
SIDE_BOX = 5.5  #: half-size of the side-street junction box [m]

#: tunable parameters (``simulate(**params)``) and their defaults, paper mode
DEFAULTS: dict = {
    "noise": 0.25,  # measurement noise sd per axis [m]
    "drop_rate": (0.10, 0.20),  # per-vehicle probability range of a random dropped frame
    "burst_prob": 0.25,  # probability that a track has one occlusion burst
    "burst_len": (3, 8),  # burst length range [frames]
    "freeze_prob": 0.004,  # probability per frame that the video freezes (all vehicles)
    "freeze_len": (2, 6),  # freeze length range [frames]
    "jitter": 0.15,  # timestamp jitter sd as a fraction of the frame period
    "offset_scale": 0.4,  # detected point = centre + scale * camera-facing half extents
    "camera": (-25.0, -35.0),  # camera position on the ground plane [m]
    "half_length": (2.1, 2.5),  # vehicle half-length range [m]
    "half_width": (0.85, 0.95),  # vehicle half-width range [m]
    "lateral_sd": 0.4,  # per-vehicle lateral offset sd within the lane [m]
    "cruise": (6.0, 12.0),  # cruise speed range [m/s]
    "lat_acc": (3.5, 5.0),  # lateral acceleration limit in turns [m/s^2]
    "accel": (1.5, 2.5),  # longitudinal acceleration range [m/s^2]
    "decel": (2.0, 3.5),  # longitudinal deceleration range [m/s^2]
    "radius_sd": 0.4,  # sd of the turn radius around the nominal corner radius [m]
    "headway": (0.8, 2.2),  # range of the gap between successive vehicles' start [s]
    "start_before": (0.0, 2.5),  # first position: distance before the stop line [m]
    "duration": (3.0, 3.5),  # track duration range [s] (paper mode)
    "short_fraction": 0.15,  # share of tracks with a shorter duration (paper mode)
    "short_duration": (2.5, 3.0),  # shorter duration range [s] (paper mode)
    "balance": 0.15,  # movement shares are 1/n * (1 + U(-balance, balance)), renormalised
}

#: overrides of :data:`DEFAULTS` in realistic mode, plus realistic-only parameters
REALISTIC_DEFAULTS: dict = {
    "cruise": (5.0, 14.0),
    "start_before": (20.0, 40.0),
    "after": (20.0, 40.0),  # track continues this far past the junction box [m]
    "stop_fraction": 0.20,  # probability that a vehicle reaching a free stop line stops
    "queue": 1,  # 1: vehicles queue behind waiting ones (more stop); 0: independent stops
    "queue_gap": (6.5, 8.0),  # stop-position spacing in a queue [m]
    "startup": (1.2, 2.0),  # a queued vehicle moves off this long after the one ahead [s]
    "min_headway": (1.2, 2.0),  # shortest time gap between vehicles of a lane at the stop line [s]
    "wait": (1.0, 10.0),  # waiting time range at the stop line [s]
    "stop_before": (0.3, 2.0),  # where a stopping vehicle halts, before the stop line [m]
    "mid_scene_fraction": 0.07,  # share of tracks first seen inside the junction box
    "side_fraction": 0.10,  # share of vehicles using the side street
}


#: realistic mode, ``approaches=1``: default start gap range [s] (one lane takes all vehicles)
REALISTIC_SINGLE_LANE_HEADWAY = (2.5, 5.5)


def movement_names(approaches: int = 1, realistic: bool = False) -> list[str]:
    """All movement names of a scene, in the fixed order used for :attr:`SimResult.movements`."""
    arms = ARMS[:1] if approaches == 1 else ARMS
    out = []
    for i, arm in enumerate(arms):
        for turn in TURNS:
            if realistic:
                out.append(f"{arm}_to_{ARMS[(i + {'left': 3, 'straight': 2, 'right': 1}[turn]) % 4]}")
            else:
                out.append(f"{arm}_{turn}")
    if realistic:
        out += ["X_to_E", "E_to_X"]
    return out


@dataclass(frozen=True)
class SimTruth:
    """Noise-free truth, row-aligned with :attr:`SimResult.detections`.

    ``x_true``, ``y_true``: vehicle centre [m]; ``heading`` [rad, counter-clockwise from +x];
    ``speed`` [m/s]; ``offset_x``, ``offset_y``: the detector's orientation-dependent offset
    [m], so that ``detection = true + offset + noise``; ``arc`` [m]: distance travelled along
    the path from the vehicle's first simulated position; ``frame``: index of the camera
    frame (into :attr:`SimResult.frame_times`) the detection belongs to.
    """

    x_true: np.ndarray
    y_true: np.ndarray
    heading: np.ndarray
    speed: np.ndarray
    offset_x: np.ndarray
    offset_y: np.ndarray
    arc: np.ndarray
    frame: np.ndarray


@dataclass(frozen=True)
class SimResult:
    """A simulated recording.

    * ``detections``: the canonical table (``source`` is ``""``), sorted by time then track;
    * ``labels``: track id -> movement name (ground truth);
    * ``movements``: every movement name of the scene in a fixed order;
    * ``truth``: :class:`SimTruth`, aligned row by row with ``detections``;
    * ``tracks``: per-track arrays in track-id order: ``track_id``, ``movement``,
      ``t_start`` [s] (vehicle enters the simulated path), ``cruise`` [m/s], ``stopped``
      (bool), ``wait`` [s], ``first_distance`` [m] (distance of the first detection before
      the stop line; negative once past it), ``queued`` (bool: stopped behind a waiting
      vehicle), ``mid_scene`` (bool, first seen inside the
      junction box), ``n_rows``, ``lateral_offset`` [m], ``turn_radius`` [m] (NaN for
      straight movements), ``half_length``, ``half_width`` [m] (vehicle size);
    * ``meta``: the parameters used (JSON-serialisable);
    * ``frame_times``: the time [s] of every camera frame of the recording, including frames
      in which no vehicle was detected (frozen video, empty scene).
    """

    detections: Detections
    labels: dict[str, str]
    movements: list[str]
    truth: SimTruth
    tracks: dict[str, np.ndarray] = field(default_factory=dict)
    meta: dict = field(default_factory=dict)
    frame_times: np.ndarray = field(default_factory=lambda: np.empty(0))

    def __len__(self) -> int:
        return len(self.detections)


FRACTIONS = ("queue", "burst_prob", "freeze_prob", "short_fraction", "stop_fraction", "mid_scene_fraction", "side_fraction", "drop_rate")
POSITIVE = ("min_headway", "queue_gap", "startup", "cruise", "lat_acc", "accel", "decel", "headway", "duration", "short_duration", "half_length", "half_width", "burst_len", "freeze_len")


def check_params(P: dict) -> None:
    """Raise :class:`UsageError` for a parameter of the wrong shape or out of range."""
    for key, default in {**DEFAULTS, **REALISTIC_DEFAULTS}.items():
        if key not in P:
            continue
        val = P[key]
        want = len(default) if isinstance(default, tuple) else 0
        try:
            arr = np.asarray(val, dtype=np.float64)
        except (TypeError, ValueError):
            raise UsageError(f"simulation parameter {key} must be numeric (got {val!r})") from None
        if want and arr.shape != (want,) or not want and arr.shape != ():
            shape = f"{want} numbers (e.g. {','.join(str(v) for v in default)})" if want else "one number"
            raise UsageError(f"simulation parameter {key} needs {shape} (got {val!r})")
        if not np.all(np.isfinite(arr)):
            raise UsageError(f"simulation parameter {key} must be finite (got {val!r})")
        if want == 2 and key != "camera" and arr[0] > arr[1]:
            raise UsageError(f"simulation parameter {key} is a range lo,hi with lo <= hi (got {val!r})")
        if key in FRACTIONS and (np.any(arr < 0) or np.any(arr > 1)):
            raise UsageError(f"simulation parameter {key} is a fraction in [0, 1] (got {val!r})")
        if key in POSITIVE and np.any(arr <= 0):
            raise UsageError(f"simulation parameter {key} must be positive (got {val!r})")
        if key not in POSITIVE and key != "camera" and np.any(arr < 0):
            raise UsageError(f"simulation parameter {key} must be >= 0 (got {val!r})")
    if P["drop_rate"][1] >= 0.95:
        raise UsageError(f"drop_rate must stay below 0.95 (got {P['drop_rate']!r})")
