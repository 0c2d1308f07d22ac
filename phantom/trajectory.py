"""Camera trajectories of one exploration: a fast jittery entry, a careful withdrawal, a retroflexion.

Everything is expressed in material coordinates (arc length of the camera, lateral offset as a fraction
of the local radius, view angles), so the pose follows the deformed colon of each exploration.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from colonmapper.conf import load_conf

_PHANTOM = load_conf("phantom")  # conf/phantom.yaml: the defaults below are its trajectory and nuisance settings
_T = _PHANTOM["trajectory"]


@dataclass
class TrajectoryConfig:
    entry_speed: float = _T["entry_speed"]  # multiplier of the average speed
    withdrawal_speed: float = _T["withdrawal_speed"]
    jitter_deg: float = _T["jitter_deg"]
    look_around_deg: float = _T["look_around_deg"]
    roll_deg: float = _T["roll_deg"]
    lateral_offset: float = _T["lateral_offset"]  # fraction of the radius
    pauses: bool = _T["pauses"]
    back_and_forth: bool = _T["back_and_forth"]
    retroflexion: bool = _T["retroflexion"]
    retroflexion_fraction: float = _T["retroflexion_fraction"]
    nuisances: dict = field(default_factory=lambda: dict(_PHANTOM["nuisances"]))
    nuisance_rate: float = _PHANTOM["nuisance_rate"]  # multiplier of event frequencies


NUISANCES = tuple(_PHANTOM["nuisances"])


@dataclass
class Trajectory:
    phase: np.ndarray  # 0 entry, 1 withdrawal
    s: np.ndarray  # camera arc length (mm)
    offset: np.ndarray  # (N, 2) lateral offset as fraction of radius along (N1, N2)
    yaw: np.ndarray  # rad, rotation about N2 (left/right)
    pitch: np.ndarray  # rad, rotation about N1
    roll: np.ndarray
    retro: np.ndarray  # retroflexion bend angle (rad), 0 = looking towards the cecum
    flags: dict  # nuisance name -> (N,) bool
    time: np.ndarray  # seconds (for peristalsis)


def _smooth_noise(rng: np.random.Generator, n: int, scale: float, width: float) -> np.ndarray:
    x = rng.normal(0, 1, n + int(6 * width) + 1)
    k = np.exp(-0.5 * (np.arange(-3 * width, 3 * width + 1) / max(width, 1e-3)) ** 2)
    y = np.convolve(x, k / np.sqrt((k**2).sum()), mode="valid")[:n]
    return scale * y


def _events(rng: np.random.Generator, n: int, rate_per_100: float, length: tuple[int, int]) -> np.ndarray:
    out = np.zeros(n, bool)
    count = rng.poisson(rate_per_100 * n / 100.0)
    for _ in range(count):
        a = int(rng.integers(0, max(1, n - 1)))
        out[a : a + int(rng.integers(*length))] = True
    return out


def _entry(rng: np.random.Generator, n: int, s_start: float, s_end: float, cfg: TrajectoryConfig, nz: dict):
    """The entry: monotone but irregular progress, with turns towards the wall (wall close-ups)."""
    rate = cfg.nuisance_rate
    speed = np.clip(1 + _smooth_noise(rng, n, 0.8, 3), 0.05, None) * cfg.entry_speed
    s_entry = s_start + (s_end - s_start) * np.cumsum(speed) / speed.sum()
    yaw_e = _smooth_noise(rng, n, np.deg2rad(cfg.jitter_deg), 1.5)
    pitch_e = _smooth_noise(rng, n, np.deg2rad(cfg.jitter_deg), 1.5)
    off_e = np.stack([_smooth_noise(rng, n, cfg.lateral_offset, 8) for _ in range(2)], 1)
    wall = _events(rng, n, 1.2 * rate, (6, 14)) if nz["wall_closeup"] else np.zeros(n, bool)
    if wall.any():  # turn towards the wall and approach it
        direction = rng.uniform(0, 2 * np.pi)
        ramp = np.convolve(wall.astype(float), np.ones(5) / 5, mode="same")
        yaw_e += ramp * np.deg2rad(75) * np.cos(direction)
        pitch_e += ramp * np.deg2rad(75) * np.sin(direction)
        off_e += ramp[:, None] * 0.65 * np.array([np.sin(direction), -np.cos(direction)])[None]

    return s_entry, yaw_e, pitch_e, off_e, wall


def _withdrawal(rng: np.random.Generator, n: int, s_end: float, cfg: TrajectoryConfig):
    """The withdrawal: slower, pauses, back-and-forth, looking around; ends with a retroflexion in the rectum."""
    n_retro = int(round(n * cfg.retroflexion_fraction)) if cfg.retroflexion else 0
    n_w = n - n_retro
    s_retro = 60.0
    speed = np.clip(1 + _smooth_noise(rng, n_w, 0.4, 6), 0.05, None) * cfg.withdrawal_speed
    if cfg.pauses:
        speed[_events(rng, n_w, 1.0, (5, 15))] = 0.02
    if cfg.back_and_forth:
        speed[_events(rng, n_w, 0.8, (4, 10))] *= -0.6
    prog = np.cumsum(speed)
    prog = (prog - prog.min()) / (prog.max() - prog.min() + 1e-9)
    prog = np.maximum.accumulate(prog) * 0.5 + 0.5 * prog  # keep back-and-forth short
    prog = (prog - prog[0]) / (prog[-1] - prog[0] + 1e-9)
    s_with = s_end - (s_end - s_retro) * prog
    t = np.arange(n_w)
    look = np.deg2rad(cfg.look_around_deg)
    yaw_w = look * np.sin(2 * np.pi * t / rng.uniform(25, 40)) + _smooth_noise(rng, n_w, np.deg2rad(2), 2)
    pitch_w = look * np.sin(2 * np.pi * t / rng.uniform(30, 50) + 1.0) + _smooth_noise(rng, n_w, np.deg2rad(2), 2)
    off_w = np.stack([_smooth_noise(rng, n_w, cfg.lateral_offset * 0.7, 12) for _ in range(2)], 1)
    retro_w = np.zeros(n_w)
    if n_retro:
        bend = np.deg2rad(165) * np.clip(np.linspace(0, 1.4, n_retro), 0, 1)
        s_with = np.r_[s_with, np.full(n_retro, s_retro) + np.linspace(0, 25, n_retro)]
        yaw_w = np.r_[yaw_w, _smooth_noise(rng, n_retro, np.deg2rad(3), 2)]
        pitch_w = np.r_[pitch_w, _smooth_noise(rng, n_retro, np.deg2rad(3), 2)]
        off_w = np.r_[off_w, np.zeros((n_retro, 2))]
        retro_w = np.r_[retro_w, bend]

    return s_with, yaw_w, pitch_w, off_w, retro_w, n_w


def _nuisance_flags(rng, n: int, n_w: int, wall, s_entry, s_with, nz: dict, rate: float) -> dict[str, np.ndarray]:
    """Per frame, which nuisances it shows (the entry's wall close-ups given)."""
    N = len(s_entry) + len(s_with)
    flags = {k: np.zeros(N, bool) for k in NUISANCES}
    flags["wall_closeup"][:n] = wall
    if nz["redout"]:
        flags["redout"] = _events(rng, N, 0.4 * rate, (2, 5))
        flags["redout"][n + n_w :] = False
    if nz["motion_blur"]:
        # blur where the scope moves fast: the entry's rushes; the careful withdrawal rarely blurs
        fast = np.r_[np.abs(np.gradient(s_entry)) > 5.0, np.abs(np.gradient(s_with)) > 7.0]
        flags["motion_blur"] = fast | _events(rng, N, 1.0 * rate, (1, 3))
    if nz["overexposed"]:
        flags["overexposed"] = _events(rng, N, 0.4 * rate, (2, 5))
    if nz["underexposed"]:
        flags["underexposed"] = _events(rng, N, 0.4 * rate, (2, 5)) & ~flags["overexposed"]
    return flags


def make_trajectory(
    rng: np.random.Generator,
    length_mm: float,
    frames_per_phase: int,
    cfg: TrajectoryConfig,
    fps: float = _PHANTOM["fps"],
    end_margin_mm: float = 45.0,
) -> Trajectory:
    n = int(frames_per_phase)
    s_start, s_end = 35.0, length_mm - end_margin_mm
    nz = {**_PHANTOM["nuisances"], **cfg.nuisances}
    rate = cfg.nuisance_rate

    s_entry, yaw_e, pitch_e, off_e, wall = _entry(rng, n, s_start, s_end, cfg, nz)
    s_with, yaw_w, pitch_w, off_w, retro_w, n_w = _withdrawal(rng, n, s_end, cfg)
    s = np.r_[s_entry, s_with]
    N = len(s)
    roll = np.cumsum(_smooth_noise(rng, N, np.deg2rad(cfg.roll_deg) / 10, 4))
    offset = np.clip(np.r_[off_e, off_w], -0.75, 0.75)
    flags = _nuisance_flags(rng, n, n_w, wall, s_entry, s_with, nz, rate)
    phase = np.r_[np.zeros(n, int), np.ones(N - n, int)]
    return Trajectory(
        phase=phase,
        s=s,
        offset=offset,
        yaw=np.r_[yaw_e, yaw_w],
        pitch=np.r_[pitch_e, pitch_w],
        roll=roll,
        retro=np.r_[np.zeros(n), retro_w],
        flags=flags,
        time=np.arange(N) / fps,
    )
