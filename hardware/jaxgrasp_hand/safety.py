"""Calibration files and the one gate every command that can make a finger press passes.

A calibration maps FORCE_SET/FORCE_ACT units to newtons per finger:
``F = newton_per_unit · units + offset_N``, valid for ``units ∈ [min_units, max_units]``.
It is per hand and per finger and lives in a JSON file, never in code
(``examples/calibration_public_fit.json`` holds the one public fit of SPEC §9 as
an example, not as truth: it comes from one, reportedly damaged, hand). A slope outside
[0.5, 2] × the public figure of its channel (:data:`NOMINAL_N_PER_UNIT`) is refused: a
calibration that says 2.5 N is 1000 units would otherwise command full scale.

:func:`gate` checks every commanded force, *all before anything is sent*; a violation refuses
the whole command with :class:`SafetyError` saying why (never a silent clamp):

1. finite and ≥ 0;
2. ≤ the force table's non-destructive grasping limit f_g;
3. ≤ the driver's hard ceiling (its own config, default :data:`HARD_CEILING_N`);
4. inside the calibrated range of that finger, the units an integer in 0..1000 and at most
   :data:`UNIT_CAP` (the hard ceiling at the public figure's slope: it does not come from
   the calibration file);
5. the force the finger will *reach*, not the threshold it is sent: a closing finger overshoots
   its threshold in the register's units, and stops on what its drifting sensor reads
   (:mod:`jaxgrasp_hand.closing`: peak ≤ k(speed) · units + 30, SPEC §9, §13), so the calibration
   applied to those units, offset included, must stay within 2 and 3.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

from . import closing
from .closing import max_speed_for, overshoot  # noqa: F401  (re-exported: the driver's public names)
from .protocol import CHANNELS

# The vendor's rated fingertip force for the fingers is 10 N (15 N thumb); the driver
# never commands more than this whatever a file says, unless its own config lowers it.
HARD_CEILING_N = 10.0

# Public per-finger slopes (SPEC §9: index 0.00748, middle 0.00645, thumb bend 0.01255 N/unit;
# ring and little as the mean of index and middle, thumb rotation as the thumb bend).
NOMINAL_N_PER_UNIT = {"little": 0.00697, "ring": 0.00697, "middle": 0.00645, "index": 0.00748,
                      "thumb_bend": 0.01255, "thumb_rotation": 0.01255}
SLOPE_BAND = (0.5, 2.0)  # allowed calibrated slope, relative to the public figure
# Per-channel unit cap: the hard ceiling at the public slope, at most full scale.
UNIT_CAP = {ch: min(1000, int(HARD_CEILING_N / s)) for ch, s in NOMINAL_N_PER_UNIT.items()}
class SafetyError(ValueError):
    """A command was refused by an interlock; nothing was sent."""


@dataclass(frozen=True)
class ChannelCalibration:
    newton_per_unit: float
    offset_n: float
    min_units: int = 0
    max_units: int = 1000

    def to_newton(self, units):
        return self.newton_per_unit * units + self.offset_n

    def to_units(self, force_n: float) -> float:
        return (force_n - self.offset_n) / self.newton_per_unit

    def reached(self, units, speed) -> float:
        """The force (N) a finger reaches on a threshold of ``units`` closing at ``speed``
        (:func:`jaxgrasp_hand.closing.reached_newton`)."""
        return float(closing.reached_newton(self.newton_per_unit, self.offset_n, units, speed))

    def max_speed(self, units, limit_n: float) -> int:
        """The largest speed at which a threshold of ``units`` reaches at most ``limit_n`` (0: none)."""
        if units <= 0:
            return 1000
        return max_speed_for(((limit_n - self.offset_n) / self.newton_per_unit - closing.SENSOR_NOISE_UNITS) / units)

    @property
    def force_range(self):
        return self.to_newton(self.min_units), self.to_newton(self.max_units)


@dataclass(frozen=True)
class Calibration:
    channels: dict  # channel name -> ChannelCalibration
    source: str = ""

    @classmethod
    def load(cls, path) -> "Calibration":
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise ValueError(f"calibration file {str(path)!r}: cannot be read as JSON ({e})") from None
        return cls.from_dict(data, str(path))

    @classmethod
    def from_dict(cls, data: dict, origin: str = "calibration") -> "Calibration":
        chans = data.get("channels") if isinstance(data, dict) else None
        if not isinstance(chans, dict) or not chans:
            raise ValueError(f"{origin}: needs a 'channels' object mapping channel names to fits")
        out = {}
        for name, c in chans.items():
            if name not in CHANNELS:
                raise ValueError(f"{origin}: channel {name!r} unknown; allowed: {list(CHANNELS)}")
            try:
                cal = ChannelCalibration(float(c["newton_per_unit"]), float(c["offset_N"]),
                                         int(c.get("min_units", 0)), int(c.get("max_units", 1000)))
            except (KeyError, TypeError, ValueError) as e:
                raise ValueError(f"{origin}: channel {name!r} needs numeric newton_per_unit and offset_N ({e})") from None
            if not (math.isfinite(cal.newton_per_unit) and cal.newton_per_unit > 0):
                raise ValueError(f"{origin}: {name}.newton_per_unit = {cal.newton_per_unit}: must be > 0")
            lo, hi = (b * NOMINAL_N_PER_UNIT[name] for b in SLOPE_BAND)
            if not lo <= cal.newton_per_unit <= hi:
                raise ValueError(f"{origin}: {name}.newton_per_unit = {cal.newton_per_unit:g} N/unit is implausible; "
                                 f"allowed {lo:.4g}..{hi:.4g} ({SLOPE_BAND[0]:g}–{SLOPE_BAND[1]:g} × the public "
                                 f"{NOMINAL_N_PER_UNIT[name]:g}); recalibrate the finger")
            if not math.isfinite(cal.offset_n):
                raise ValueError(f"{origin}: {name}.offset_N must be finite")
            if not 0 <= cal.min_units < cal.max_units <= 1000:
                raise ValueError(f"{origin}: {name} units range [{cal.min_units}, {cal.max_units}] must lie in 0..1000")
            out[name] = cal
        return cls(out, str(data.get("source", "")))


def gate(forces_n: dict, calibration: Calibration, grasp_limit_n: float, hard_ceiling_n: float = HARD_CEILING_N,
         speed: int | None = None) -> dict:
    """The one check of every force command; returns FORCE_SET units per channel.

    ``speed``: the closing speed the thresholds will be reached at; the overshoot it causes must
    keep the reached force within the limits (None: the threshold alone is checked, for a
    command that closes nothing). Raises :class:`SafetyError` naming the channel, the value and
    the limit it breaks.
    """
    if isinstance(hard_ceiling_n, bool) or not (isinstance(hard_ceiling_n, (int, float)) and math.isfinite(hard_ceiling_n)
                                                and hard_ceiling_n > 0):
        raise SafetyError(f"--ceiling {hard_ceiling_n!r}: must be a positive number of newtons, at most "
                          f"{HARD_CEILING_N:g}")
    if hard_ceiling_n > HARD_CEILING_N:
        raise SafetyError(f"--ceiling {hard_ceiling_n:g} N: above the driver's hard ceiling {HARD_CEILING_N:g} N; "
                          "it can only be lowered")
    if isinstance(grasp_limit_n, bool) or not (isinstance(grasp_limit_n, (int, float)) and math.isfinite(grasp_limit_n)
                                               and grasp_limit_n > 0):
        raise SafetyError(f"table grasp_limit {grasp_limit_n!r}: must be a positive number of newtons")
    if speed is not None and (isinstance(speed, bool) or not isinstance(speed, int) or not 1 <= speed <= 1000):
        raise SafetyError(f"--speed {speed!r}: must be an integer in 1..1000")
    limit = min(float(grasp_limit_n), float(hard_ceiling_n))
    units = {}
    for ch, f in forces_n.items():
        if ch not in CHANNELS:
            raise SafetyError(f"channel {ch!r}: unknown; allowed: {list(CHANNELS)}")
        if ch not in calibration.channels:
            raise SafetyError(f"channel {ch!r}: not in the calibration file; calibrate it before commanding a force")
        if not isinstance(f, (int, float)) or isinstance(f, bool) or not math.isfinite(f):
            raise SafetyError(f"{ch}: force {f!r} is not a finite number")
        if f < 0:
            raise SafetyError(f"{ch}: force {f} N is negative")
        if f > grasp_limit_n:
            raise SafetyError(f"{ch}: force {f:.3f} N exceeds the table's non-destructive grasp limit {grasp_limit_n} N")
        if f > hard_ceiling_n:
            raise SafetyError(f"{ch}: force {f:.3f} N exceeds the driver's hard ceiling {hard_ceiling_n} N")
        cal = calibration.channels[ch]
        lo, hi = cal.force_range
        if not lo <= f <= hi:
            raise SafetyError(f"{ch}: force {f:.3f} N is outside the calibrated range [{lo:.3f}, {hi:.3f}] N")
        u = round(cal.to_units(f))
        if not (cal.min_units <= u <= cal.max_units and 0 <= u <= 1000):
            raise SafetyError(f"{ch}: {f:.3f} N maps to {u} units, outside [{cal.min_units}, {cal.max_units}]")
        if u > UNIT_CAP[ch]:
            raise SafetyError(f"{ch}: {f:.3f} N maps to {u} units, above the channel's cap {UNIT_CAP[ch]} (the hard "
                              f"ceiling at the public {NOMINAL_N_PER_UNIT[ch]:g} N/unit)")
        if speed is not None:
            reached = cal.reached(u, speed)
            if reached > limit:
                ok = cal.max_speed(u, limit)
                raise SafetyError(f"{ch}: a {f:.3f} N threshold ({u} units) closing at speed {speed} overshoots to "
                                  f"{round(closing.worst_peak_units(u, speed))} units, about {reached:.2f} N "
                                  f"(× {overshoot(speed):.3f} in units and the sensor's {closing.SENSOR_NOISE_UNITS}-unit "
                                  f"drift, SPEC §13), above the limit {limit:g} N; "
                                  + (f"use --speed {ok} or lower" if ok else "lower the force: even the slowest "
                                     "closing overshoots past the limit"))
        units[ch] = int(u)
    return units


def check_forces(forces_n: dict, calibration: Calibration, grasp_limit_n: float,
                 hard_ceiling_n: float = HARD_CEILING_N) -> dict:
    """:func:`gate` without a closing speed (the threshold alone)."""
    return gate(forces_n, calibration, grasp_limit_n, hard_ceiling_n)
