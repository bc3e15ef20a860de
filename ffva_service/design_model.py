"""The controller's linear model of one actuator: the map from its inner position loop's reference to
the LVDT reading at the tick rate,

    G(z) = z^-d B(z^-1) / A(z^-1),   A(0) = 1,  B(0) != 0,

with its JSON form (models/<valve>.json in a data directory). The repetitive design, the controller
and identification read it; the emulator's linearisation (plant_emulator/linear_model.py) and
`ffva identify` make it, both through inner_loop.close_inner_loop.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

MODEL_SCHEMA = "ffva.design_model/1"
DEFAULT_INNER_LOOP_GAIN_V_PER_MM = 1.0
COMMAND_DELAY_TICKS = 1  # wire contract: the command answering sample k acts from t(k+1)


@dataclass(frozen=True)
class DesignModel:
    """G(z) = z^-delay_ticks * B(z^-1)/A(z^-1), from the inner loop's reference (mm) to the LVDT (mm)."""

    valve: str
    fs_hz: float
    inner_loop_gain_v_per_mm: float
    delay_ticks: int
    a: tuple[float, ...]
    b: tuple[float, ...]
    operating_lift_mm: float
    holding_servo_v: float
    source: str

    def __post_init__(self) -> None:
        if not self.a or abs(self.a[0] - 1.0) > 1e-12:
            raise ValueError("model: a must start with 1")
        if not self.b or self.b[0] == 0.0:
            raise ValueError("model: b must start with a non-zero coefficient")
        if self.delay_ticks < 0:
            raise ValueError("model: delay_ticks must be non-negative")
        if not all(math.isfinite(v) for v in (*self.a, *self.b)):
            raise ValueError("model: coefficients must be finite")
        object.__setattr__(self, "a", tuple(float(v) for v in self.a))
        object.__setattr__(self, "b", tuple(float(v) for v in self.b))

    def frequency_response(self, freq_hz) -> np.ndarray:
        """Complex G(e^{j w T}) at the given frequencies."""
        w = 2.0 * np.pi * np.asarray(freq_hz, dtype=float) / self.fs_hz
        zinv = np.exp(-1j * w)
        num = np.polyval(list(reversed(self.b)), zinv) * zinv ** self.delay_ticks
        den = np.polyval(list(reversed(self.a)), zinv)
        return num / den

    @property
    def dc_gain(self) -> float:
        return float(sum(self.b) / sum(self.a))

    def poles(self) -> np.ndarray:
        return np.roots(self.a)

    def zeros(self) -> np.ndarray:
        return np.roots(self.b) if len(self.b) > 1 else np.array([])

    def to_dict(self) -> dict:
        d = asdict(self)
        d["schema"] = MODEL_SCHEMA
        d["a"] = list(self.a)
        d["b"] = list(self.b)
        return d

    @classmethod
    def from_dict(cls, data: dict) -> "DesignModel":
        if not isinstance(data, dict) or data.get("schema") != MODEL_SCHEMA:
            raise ValueError(f"model file: schema must be {MODEL_SCHEMA!r}")
        try:
            return cls(
                valve=str(data["valve"]), fs_hz=float(data["fs_hz"]),
                inner_loop_gain_v_per_mm=float(data["inner_loop_gain_v_per_mm"]),
                delay_ticks=int(data["delay_ticks"]), a=tuple(data["a"]), b=tuple(data["b"]),
                operating_lift_mm=float(data["operating_lift_mm"]), holding_servo_v=float(data["holding_servo_v"]),
                source=str(data["source"]),
            )
        except KeyError as e:
            raise ValueError(f"model file: missing field {e.args[0]!r}") from None
        except (TypeError, ValueError) as e:
            raise ValueError(f"model file: {e}") from None
