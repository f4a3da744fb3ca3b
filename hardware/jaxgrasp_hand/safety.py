"""Calibration files and the safety interlocks every force command passes.

A calibration maps FORCE_SET/FORCE_ACT units to newtons per finger:
``F = newton_per_unit · units + offset_N``, valid for ``units ∈ [min_units, max_units]``.
It is per hand and per finger and lives in a JSON file, never in code
(``examples/calibration_public_fit.json`` holds the one public fit of SPEC §9 as
an example, not as truth: it comes from one, reportedly damaged, hand).

Checks on every commanded force, *all before anything is sent*; a violation refuses
the whole command with :class:`SafetyError` saying why (never a silent clamp):

1. finite and ≥ 0;
2. ≤ the force table's non-destructive grasping limit f_g;
3. ≤ the driver's hard ceiling (its own config, default :data:`HARD_CEILING_N`);
4. inside the calibrated range of that finger, and the units an integer in 0..1000.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

from .protocol import CHANNELS

# The vendor's rated fingertip force for the fingers is 10 N (15 N thumb); the driver
# never commands more than this whatever a file says, unless its own config lowers it.
HARD_CEILING_N = 10.0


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
        chans = data.get("channels")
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
            if not math.isfinite(cal.offset_n):
                raise ValueError(f"{origin}: {name}.offset_N must be finite")
            if not 0 <= cal.min_units < cal.max_units <= 1000:
                raise ValueError(f"{origin}: {name} units range [{cal.min_units}, {cal.max_units}] must lie in 0..1000")
            out[name] = cal
        return cls(out, str(data.get("source", "")))


def check_forces(forces_n: dict, calibration: Calibration, grasp_limit_n: float,
                 hard_ceiling_n: float = HARD_CEILING_N) -> dict:
    """Validate every commanded force; return FORCE_SET units per channel.

    Raises :class:`SafetyError` naming the channel, the value and the limit it breaks.
    """
    if not (isinstance(hard_ceiling_n, (int, float)) and math.isfinite(hard_ceiling_n) and hard_ceiling_n > 0):
        raise SafetyError(f"hard ceiling {hard_ceiling_n!r}: must be a positive number of newtons")
    hard_ceiling_n = min(float(hard_ceiling_n), HARD_CEILING_N)
    if not (isinstance(grasp_limit_n, (int, float)) and math.isfinite(grasp_limit_n) and grasp_limit_n > 0):
        raise SafetyError(f"table grasp_limit {grasp_limit_n!r}: must be a positive number of newtons")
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
        units[ch] = int(u)
    return units
