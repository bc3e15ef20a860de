"""Robust repetitive control design (Tomizuka-Tsao-Chew 1989, Tsao-Tomizuka 1994); see docs/control-method.md.

Given the design model G = z^-d B(z^-1)/A(z^-1) of one actuator:
- split B = B+ B-: B+ holds the cancellable zeros (inside the unit circle and not oscillatory near -1),
  B- the rest (the sampling zeros outside the unit circle) and the gain;
- the zero-phase-error learning filter L = z^d A(z^-1) B-(z) / (B+(z^-1) b), b >= max |B-|^2, so that
  G L = |B-|^2 / b: real, between 0 and 1;
- the correction on a repeated segment is u_next = q (u + kr L e), q a zero-phase low-pass: the
  binomial ((z + 2 + z^-1)/4)^order, or a Kaiser-windowed FIR with a stated cut-off;
- kr may be shaped in frequency: kr at low frequencies (fast learning), kr_high above kr_corner_hz
  (a zero-phase FIR blend), so q can pass the sharp repeatable errors while the margin stays positive;
- robust stability needs |q| |1 - kr(f) |B-|^2/b (1 + Delta)| < 1 at every frequency.

On a finite segment the non-causal filters read the stored repetition extended with its edge values
(zero padding turns the edges into kinks, which the plant inverse turns into spikes). Everything is
linear, so the update is two precomputed matrices: u_next = W Q u + W Q K M e, with W the fade window
and K the (shaped) learning gain.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy import signal

from ffva_service.design_model import DesignModel

# Zeros this close to the unit circle, or oscillatory ones near -1, are not cancelled.
CANCEL_RADIUS = 0.9995
OSCILLATORY_RADIUS = 0.7


@dataclass(frozen=True)
class ZeroSplit:
    b_plus: np.ndarray  # monic, in powers of z^-1
    b_minus: np.ndarray  # carries B's gain, in powers of z^-1
    zeros_plus: np.ndarray
    zeros_minus: np.ndarray


def split_zeros(b: np.ndarray) -> ZeroSplit:
    b = np.asarray(b, dtype=float)
    zeros = np.roots(b) if b.size > 1 else np.array([])
    cancel = [(abs(z) < CANCEL_RADIUS) and not (z.real < 0 and abs(z) > OSCILLATORY_RADIUS) for z in zeros]
    zp = zeros[np.array(cancel, dtype=bool)] if zeros.size else zeros
    zm = zeros[~np.array(cancel, dtype=bool)] if zeros.size else zeros
    b_plus = np.real(np.poly(zp)) if zp.size else np.array([1.0])
    b_minus = b[0] * (np.real(np.poly(zm)) if zm.size else np.array([1.0]))
    return ZeroSplit(b_plus, b_minus, zp, zm)


def _zinv_poly(coeffs: np.ndarray, zinv: np.ndarray) -> np.ndarray:
    return np.polyval(np.asarray(coeffs)[::-1], zinv)


@dataclass(frozen=True)
class RepetitiveDesign:
    """The learning law of one actuator: zero split, b, q, kr, and its frequency-domain checks."""

    model: DesignModel
    split: ZeroSplit
    b_scale: float
    q_taps: tuple[float, ...]  # symmetric, centre tap in the middle: zero phase
    q_label: str
    kr: float  # the learning gain at low frequencies
    kr_taps: tuple[float, ...] = (1.0,)  # symmetric zero-phase taps of kr(f); (kr,) when not shaped
    kr_label: str = ""

    @classmethod
    def from_model(cls, model: DesignModel, *, kr: float = 1.0, q_order: int = 2, q_cutoff_hz: float | None = None,
                   q_taps: int = 31, b_margin: float = 1.0, kr_high: float | None = None,
                   kr_corner_hz: float = 400.0) -> "RepetitiveDesign":
        """q is the binomial of q_order, or with q_cutoff_hz a Kaiser-windowed FIR of q_taps taps; the
        learning gain is kr, or with kr_high, kr below kr_corner_hz blending into kr_high above it."""
        if not 0 < kr <= 2:
            raise ValueError(f"kr must lie in (0, 2], got {kr}")
        k_taps, k_label = kr_filter_taps(model.fs_hz, kr, kr_high, kr_corner_hz)
        if b_margin < 1.0:
            raise ValueError("b_margin must be at least 1 (b >= max |B-|^2)")
        split = split_zeros(np.array(model.b))
        w = np.linspace(0, np.pi, 4097)
        bm2 = np.abs(_zinv_poly(split.b_minus, np.exp(-1j * w))) ** 2
        taps, label = q_filter_taps(model.fs_hz, q_order=q_order, q_cutoff_hz=q_cutoff_hz, q_taps=q_taps)
        return cls(model, split, float(bm2.max() * b_margin), tuple(taps), label, float(kr), tuple(k_taps), k_label)

    # ---------------------------------------------------------------- frequency domain
    def _w(self, freq_hz) -> np.ndarray:
        return 2 * np.pi * np.asarray(freq_hz, dtype=float) / self.model.fs_hz

    def learning_gain(self, freq_hz) -> np.ndarray:
        """G L = |B-|^2 / b on the model: real, in [0, 1]."""
        return np.abs(_zinv_poly(self.split.b_minus, np.exp(-1j * self._w(freq_hz)))) ** 2 / self.b_scale

    def q_response(self, freq_hz) -> np.ndarray:
        """q(e^{jw}): real (zero phase)."""
        return _zero_phase_response(self.q_taps, self._w(freq_hz))

    def kr_response(self, freq_hz) -> np.ndarray:
        """kr(e^{jw}): real (zero phase); the constant kr when not shaped."""
        return _zero_phase_response(self.kr_taps, self._w(freq_hz))

    def stability_margin(self, freq_hz, delta) -> tuple[float, float]:
        """min over frequency of 1 - |q| |1 - kr(f) |B-|^2/b (1 + Delta)|, and the frequency where it is least."""
        m = 1 - np.abs(self.q_response(freq_hz)) * np.abs(
            1 - self.kr_response(freq_hz) * self.learning_gain(freq_hz) * (1 + np.asarray(delta)))
        i = int(np.argmin(m))
        return float(m[i]), float(np.asarray(freq_hz)[i])

    def margin_for_any_delta(self, freq_hz) -> np.ndarray:
        """1 - |q| (|1 - kr(f) |B-|^2/b| + |kr(f) |B-|^2/b|) at each frequency: the robust margin for the
        worst Delta of modulus up to 1 (where Delta is not measured, or not trusted)."""
        kg = self.kr_response(freq_hz) * self.learning_gain(freq_hz)
        return 1.0 - np.abs(self.q_response(freq_hz)) * (np.abs(1.0 - kg) + np.abs(kg))

    def sensitivity(self, freq_hz, period_ticks: int, delta=0.0) -> np.ndarray:
        """Error sensitivity of the equivalent periodic loop (period N ticks) at constant speed:
        S = (1 - G)(1 - q z^-N) / (1 - q z^-N (1 - kr G L)), G and G L of the plant (1 + Delta) G."""
        freq_hz = np.asarray(freq_hz, dtype=float)
        g = self.model.frequency_response(freq_hz) * (1 + np.asarray(delta))
        gl = self.learning_gain(freq_hz) * (1 + np.asarray(delta))
        zn = np.exp(-1j * self._w(freq_hz) * period_ticks)
        q = self.q_response(freq_hz)
        return (1 - g) * (1 - q * zn) / (1 - q * zn * (1 - self.kr_response(freq_hz) * gl))

    # ---------------------------------------------------------------- time domain, on a segment
    def learning_filter(self, e: np.ndarray) -> np.ndarray:
        """L e on a finite repetition, edge-extended (see the module docstring)."""
        return _learning_filter(tuple(self.model.a), tuple(self.split.b_plus), tuple(self.split.b_minus),
                                self.model.delay_ticks, self.b_scale, np.asarray(e, dtype=float))

    def update_matrices(self, n_ticks: int, window: np.ndarray, tail_ticks: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """(P_u, P_e) with u_next = P_u u + P_e e for a segment of n_ticks and fade window W.

        e is recorded over the segment and tail_ticks after it: a correction near the segment's end
        acts after the end, and the learning filter's non-causal taps must read what really happened.
        q is applied to L e over the whole extended record, never to an edge-replicated L e: L boosts
        noise by the inverse plant, and only q may take it out again.
        """
        window = np.asarray(window, dtype=float)
        if window.shape != (n_ticks,):
            raise ValueError("window must have one value per segment tick")
        n_rec = n_ticks + int(tail_ticks)
        taps = np.convolve(np.asarray(self.q_taps), np.asarray(self.kr_taps))  # q K, zero phase
        half = (taps.size - 1) // 2
        m = np.zeros((n_ticks, n_rec))
        for j in range(n_rec):
            unit = np.zeros(n_rec)
            unit[j] = 1.0
            le, lo = _learning_filter_extended(tuple(self.model.a), tuple(self.split.b_plus), tuple(self.split.b_minus),
                                               self.model.delay_ticks, self.b_scale, unit, pad=half + 2)
            filtered = np.convolve(le, taps[::-1], mode="same")
            m[:, j] = filtered[lo: lo + n_ticks]
        q = q_matrix(n_ticks, self.q_taps)
        return window[:, None] * q, window[:, None] * m


def _learning_filter_extended(a, b_plus, b_minus, d, b_scale, e, pad=0):
    """L e on the edge-extended record; returns (values, index of e[0] in them), with `pad` extra
    filtered values kept on each side beyond the record."""
    n = e.size
    n_right = d + len(b_minus) + 2 + pad
    n_left = len(a) + 2 + pad
    ext = np.concatenate([np.full(n_left, e[0]), e, np.full(n_right + len(b_minus), e[-1])])
    v = np.convolve(ext, np.asarray(a))[: ext.size]  # A(z^-1), causal; the first len(a) are transients...
    v[: len(a)] = v[len(a)]  # ...replaced by the steady value of the constant left extension
    zi = signal.lfilter_zi([1.0], np.asarray(b_plus)) * v[0]
    w, _ = signal.lfilter([1.0], np.asarray(b_plus), v, zi=zi)  # 1/B+(z^-1), causal and stable
    bm = np.asarray(b_minus)
    x = np.zeros_like(w)  # B-(z): anti-causal taps read ahead
    for k, c in enumerate(bm):
        x[: w.size - k] += c * w[k:]
    start = n_left - pad + d  # the z^d advance
    out = x[start: start + n + 2 * pad] / b_scale
    return out, pad


def _learning_filter(a, b_plus, b_minus, d, b_scale, e):
    out, lo = _learning_filter_extended(a, b_plus, b_minus, d, b_scale, e)
    return out[lo: lo + e.size]


def _zero_phase_response(taps, w) -> np.ndarray:
    taps = np.asarray(taps)
    half = (taps.size - 1) // 2
    return np.real(np.exp(-1j * np.outer(w, np.arange(-half, half + 1))) @ taps)


KR_TAPS = 41


def kr_filter_taps(fs_hz: float, kr: float, kr_high: float | None, corner_hz: float):
    """Symmetric taps of the learning gain kr(f): kr, or kr below corner_hz blending (a Kaiser FIR
    low-pass of KR_TAPS taps, unit gain at 0 Hz) into kr_high above it; and a label for reports."""
    if kr_high is None:
        return np.array([float(kr)]), f"{kr:g}"
    if not 0 < kr_high <= kr:
        raise ValueError(f"kr_high must lie in (0, kr], got {kr_high}")
    if not 0 < corner_hz < fs_hz / 2:
        raise ValueError(f"kr_corner_hz must lie in (0, {fs_hz / 2:g}), got {corner_hz}")
    low = signal.firwin(KR_TAPS, corner_hz, fs=fs_hz, window=("kaiser", 8.0))
    low = low / low.sum()
    taps = (kr - kr_high) * low
    taps[(KR_TAPS - 1) // 2] += kr_high
    return taps, f"{kr:g} at low frequencies blending to {kr_high:g} around {corner_hz:g} Hz (FIR {KR_TAPS} taps)"


def q_filter_taps(fs_hz: float, *, q_order: int = 2, q_cutoff_hz: float | None = None, q_taps: int = 31):
    """Symmetric taps of the zero-phase q filter and a label for reports. |q| <= 1 at every frequency."""
    if q_cutoff_hz is None:
        if not 0 <= q_order <= 64:
            raise ValueError(f"q_order must lie in 0..64, got {q_order}")
        taps = np.array([1.0])
        for _ in range(q_order):
            taps = np.convolve(taps, [0.25, 0.5, 0.25])
        return taps, ("1" if q_order == 0 else f"((z + 2 + z^-1)/4)^{q_order}")
    if not 0 < q_cutoff_hz < fs_hz / 2:
        raise ValueError(f"q_cutoff_hz must lie in (0, {fs_hz / 2:g}), got {q_cutoff_hz}")
    if q_taps < 3 or q_taps % 2 == 0:
        raise ValueError(f"q_taps must be odd and at least 3, got {q_taps}")
    taps = signal.firwin(q_taps, q_cutoff_hz, fs=fs_hz, window=("kaiser", 8.0))
    w = np.linspace(0, np.pi, 4097)
    half = (q_taps - 1) // 2
    resp = np.real(np.exp(-1j * np.outer(w, np.arange(-half, half + 1))) @ taps)
    taps = taps / max(1.0, float(np.abs(resp).max()))
    return taps, f"FIR {q_taps} taps, Kaiser, cut-off {q_cutoff_hz:g} Hz"


@lru_cache(maxsize=64)
def _q_matrix_cached(n: int, taps: tuple) -> np.ndarray:
    taps = np.asarray(taps)
    half = (taps.size - 1) // 2
    q = np.zeros((n, n))
    for i in range(n):
        for k, c in zip(range(-half, half + 1), taps):
            q[i, min(max(i + k, 0), n - 1)] += c  # edge extension
    return q


def q_matrix(n: int, taps) -> np.ndarray:
    """The zero-phase q filter on n samples with edge extension, as a matrix."""
    return _q_matrix_cached(int(n), tuple(float(t) for t in taps)).copy()
