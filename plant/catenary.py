"""The towline: an elastic catenary with both ends at the same height (paper eq. 6).

With T the horizontal tension (N), w the weight per unit length (N/m), L the
unstretched length (m) and EA the axial stiffness (N), the horizontal span is

    D(T) = (2T/w) asinh(w L / (2T)) + T L / EA.

Eq. (6) prints this solved for T with D on both sides; NOTES fixes that ``varpi`` is
the weight per length in N/m. There is no closed form for T(D): ``Catenary.tension``
inverts D by a bracketed, safeguarded Newton iteration.

Numerics. Write x = w L / (2T), so that D = L f(x) + T L / EA with f(x) = asinh(x)/x,
and dD/dT = (2/w) q(x) + L / EA with q(x) = asinh(x) - x / sqrt(1 + x^2).

* D is strictly increasing in T: q(0) = 0 and q'(x) = x^2 / (1 + x^2)^(3/2) > 0, so
  q > 0 and dD/dT > L/EA > 0 for every T > 0. D(0+) = 0 and D grows without bound,
  so every span > 0 has exactly one tension. D is also concave in T
  (d2D/dT2 = -(2/w) q'(x) x / T < 0): Newton from below the root climbs monotonically
  to it, and one step from above lands below it.
* Taut line (x small): asinh(x)/x and q(x) cancel to 1 - x^2/6 and x^3/3; both are
  summed from their power series below ``_SERIES_BELOW`` so that L - D and the
  slope w^2 L^3 / (12 T^3) keep full relative precision.
* Slack line (x large): x overflows as T -> 0, so above ``_LOG_ABOVE`` asinh(x) is
  log(2x) = log(w L) - log(T) (the next term, 1/(4x^2), is below one ulp), and
  D = (2T/w) asinh(x) -> 0.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import dataclass

import numpy as np

#: Below this x = wL/(2T), asinh(x)/x and q(x) are summed from their power series.
_SERIES_BELOW = 0.25
#: Terms of each series: at x = 0.25 the first one left out is below 1e-24 (relative).
_SERIES_TERMS = 20
#: Above this x, asinh(x) is log(2x): the neglected 1/(4x^2) is below 1e-17 (relative).
_LOG_ABOVE = 1e8

#: tension() stops when |D(T) - span| <= _SPAN_RTOL * span: a tenth of the 1e-12 it
#: promises, a margin that costs at most one more (quadratically convergent) step.
_SPAN_RTOL = 1e-13
#: Bracket expansion: the factor squares each step (2, 4, 16, ...), so this many steps
#: reach 2^2047 and cover every positive double from the initial guess.
_MAX_BRACKET_STEPS = 12
#: Safeguarded Newton steps. A bisection (geometric mean) halves log(hi/lo), which is
#: at most ~1500 after bracketing, so 64 bisections alone reach adjacent doubles.
_MAX_NEWTON_STEPS = 100


def _series_coefficients() -> tuple[np.ndarray, np.ndarray]:
    """Coefficients in x^2 of asinh(x)/x and of q(x)/x^3, lowest order first.

    asinh(x)/x      = sum_n (-1)^n b_n x^(2n) / (2n + 1),        b_n = C(2n, n) / 4^n
    1/sqrt(1 + x^2) = sum_n (-1)^n b_n x^(2n)
    q(x)/x = asinh(x)/x - 1/sqrt(1 + x^2) = sum_{n>=1} (-1)^(n+1) b_n 2n/(2n+1) x^(2n)
    """
    n = np.arange(_SERIES_TERMS + 1)
    b = np.array([math.comb(2 * k, k) / 4.0**k for k in n])
    sign = (-1.0) ** n
    f = sign * b / (2 * n + 1)
    q_over_x3 = (-sign * b * 2 * n / (2 * n + 1))[1:]
    return f, q_over_x3


_F_SERIES, _Q_SERIES = _series_coefficients()


def _horner(coefficients: np.ndarray, z: np.ndarray) -> np.ndarray:
    """sum_k coefficients[k] z^k."""
    result = np.full_like(z, coefficients[-1])
    for c in coefficients[-2::-1]:
        result = result * z + c
    return result


def _as_float_array(value, name: str) -> tuple[np.ndarray, bool]:
    """``value`` as a float array, and whether it was a scalar; finite values only."""
    array = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return array, array.ndim == 0


def _returned(array: np.ndarray, scalar: bool) -> np.ndarray | float:
    return float(array) if scalar else array


@dataclass(frozen=True)
class Catenary:
    """A uniform elastic towline hung between two points at the same height (SI units)."""

    length: float
    """L_R, unstretched length of the line, m."""
    weight_per_length: float
    """w, weight per unit length in N/m (mass per length times g; ``varpi`` in eq. 6)."""
    axial_stiffness: float
    """EA, Young's modulus times cross-section area, N."""

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            ok = isinstance(value, numbers.Real) and not isinstance(value, bool)
            if not (ok and math.isfinite(value) and value > 0):
                raise ValueError(f"{f.name} must be a positive finite number, got {value!r}")

    @classmethod
    def from_full_scale(
        cls,
        length: float,
        mass_per_length: float,
        axial_stiffness: float,
        length_factor: float,
        g: float = 9.81,
    ) -> Catenary:
        """The model-scale line of a full-scale one, by Froude similarity.

        ``length`` in m, ``mass_per_length`` in kg/m, ``axial_stiffness`` in N, all full
        scale; the model is ``length_factor`` times smaller. Lengths scale by 1/lam,
        weight per length (N/m) by 1/lam^2, forces (EA) by 1/lam^3; g is unchanged.
        """
        for name, value in (("length_factor", length_factor), ("g", g)):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive finite number, got {value!r}")
        return cls(
            length=length / length_factor,
            weight_per_length=mass_per_length * g / length_factor**2,
            axial_stiffness=axial_stiffness / length_factor**3,
        )

    # D(T) and dD/dT.
    def _span_and_slope(self, tension: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """D and dD/dT at tensions T > 0 (a 1-D array), by the stable forms above."""
        L, w, EA = self.length, self.weight_per_length, self.axial_stiffness
        with np.errstate(over="ignore", divide="ignore"):
            x = (w * L) / (2.0 * tension)  # inf for subnormal T: only the log branch uses it
        span = np.empty_like(tension)
        q = np.empty_like(tension)

        small = x < _SERIES_BELOW
        large = x > _LOG_ABOVE
        middle = ~(small | large)

        xs = x[small]
        span[small] = L * _horner(_F_SERIES, xs * xs)
        q[small] = xs**3 * _horner(_Q_SERIES, xs * xs)

        xm = x[middle]
        asinh_m = np.arcsinh(xm)
        span[middle] = L * asinh_m / xm
        q[middle] = asinh_m - xm / np.sqrt(1.0 + xm * xm)

        tl = tension[large]
        asinh_l = math.log(w * L) - np.log(tl)  # log(2x)
        span[large] = (2.0 * tl / w) * asinh_l
        q[large] = asinh_l - 1.0  # x / sqrt(1 + x^2) = 1 - 1/(2x^2) + ..., within 1e-16

        span += tension * (L / EA)
        slope = (2.0 / w) * q + L / EA
        return span, slope

    def span(self, tension) -> np.ndarray | float:
        """Horizontal span D (m) at horizontal tension ``tension`` >= 0 (N); D(0) = 0."""
        t, scalar = _as_float_array(tension, "tension")
        if np.any(t < 0):
            raise ValueError(f"tension must be non-negative, got {tension!r}")
        flat = t.ravel()
        result = np.zeros_like(flat)
        taut = flat > 0
        result[taut] = self._span_and_slope(flat[taut])[0]
        return _returned(result.reshape(t.shape), scalar)

    def span_slope(self, tension) -> np.ndarray | float:
        """dD/dT (m/N) at horizontal tension ``tension`` >= 0 (N); +inf at T = 0."""
        t, scalar = _as_float_array(tension, "tension")
        if np.any(t < 0):
            raise ValueError(f"tension must be non-negative, got {tension!r}")
        flat = t.ravel()
        result = np.full_like(flat, np.inf)
        taut = flat > 0
        result[taut] = self._span_and_slope(flat[taut])[1]
        return _returned(result.reshape(t.shape), scalar)

    # T(D), the inverse.
    def _initial_tension(self, span: np.ndarray) -> np.ndarray:
        """A guess at T(D) for spans > 0, from the asymptotes of D, within a few times."""
        L, w, EA = self.length, self.weight_per_length, self.axial_stiffness
        wl = w * L
        # D = L exactly: L - w^2 L^3 / (24 T^2) + T L / EA = L.
        at_length = (wl * wl * EA / 24.0) ** (1.0 / 3.0)
        guess = np.empty_like(span)

        # Slack (D < L/2): asinh(x)/x = D/L with x large, i.e. log(2x)/x ~ D/L.
        ratio = span / L
        slack = ratio < 0.5
        r = ratio[slack]
        x = np.log(2.0 / r) / r
        x = np.log(2.0 * x) / r
        guess[slack] = wl / (2.0 * x)

        # Taut, shorter than L: D ~ L - w^2 L^3 / (24 T^2), less the stretch.
        short = ~slack & (span < L)
        inelastic = wl * np.sqrt(L / (24.0 * (L - span[short])))
        guess[short] = np.minimum(inelastic, at_length)

        # Stretched (D >= L): T L / EA > D - L, and T >= T(L).
        long = span >= L
        guess[long] = np.maximum(EA * (span[long] - L) / L, at_length)
        return guess

    def _solve_tension(self, span: np.ndarray) -> np.ndarray:
        """T(D) for a 1-D array of spans > 0: bracket, then safeguarded Newton."""
        t = self._initial_tension(span)
        d, slope = self._span_and_slope(t)
        lo = np.where(d <= span, t, 0.0)  # D(lo) <= span; 0 is a bound but not usable yet
        hi = np.where(d >= span, t, np.inf)  # D(hi) >= span

        # Bracket: step outwards from the guess by factors 2, 4, 16, 256, ...
        factor = 2.0
        for _ in range(_MAX_BRACKET_STEPS):
            grow = np.isinf(hi)
            shrink = lo == 0.0
            if not (grow.any() or shrink.any()):
                break
            moving = grow | shrink
            t = np.where(grow, lo * factor, np.where(shrink, hi / factor, t))
            d_try, slope_try = self._span_and_slope(t[moving])
            d[moving], slope[moving] = d_try, slope_try
            lo = np.where(moving & (d <= span), t, lo)
            hi = np.where(moving & (d >= span), t, hi)
            factor = factor * factor
        unbracketed = np.isinf(hi) | (lo == 0.0)
        if unbracketed.any():
            raise RuntimeError(f"no finite tension brackets the spans {span[unbracketed]!r} m")

        # Newton from the last point; a step that leaves (lo, hi) becomes a bisection.
        active = np.abs(d - span) > _SPAN_RTOL * span
        for _ in range(_MAX_NEWTON_STEPS):
            if not active.any():
                return t
            newton = t + (span - d) / slope
            inside = (newton > lo) & (newton < hi)
            t = np.where(active, np.where(inside, newton, np.sqrt(lo * hi)), t)
            d_try, slope_try = self._span_and_slope(t[active])
            d[active], slope[active] = d_try, slope_try
            lo = np.where(active & (d < span), t, lo)
            hi = np.where(active & (d > span), t, hi)
            collapsed = hi <= np.nextafter(lo, np.inf)  # adjacent doubles: nothing left to gain
            active &= (np.abs(d - span) > _SPAN_RTOL * span) & ~collapsed
        if active.any():
            raise RuntimeError(
                f"tension did not converge within {_MAX_NEWTON_STEPS} steps for spans {span[active]!r} m "
                f"(residuals {(d - span)[active]!r} m)"
            )
        return t

    def tension(self, span) -> np.ndarray | float:
        """Horizontal tension T (N) at horizontal span ``span`` (m); 0 for span <= 0.

        Solves D(T) = span to a relative 1e-12 in span, elementwise over arrays.
        """
        s, scalar = _as_float_array(span, "span")
        flat = s.ravel()
        result = np.zeros_like(flat)
        taut = flat > 0
        if taut.any():
            result[taut] = self._solve_tension(flat[taut])
        return _returned(result.reshape(s.shape), scalar)

    def tension_and_slope(self, span) -> tuple[np.ndarray | float, np.ndarray | float]:
        """T(D) (N) and dT/dD = 1 / (dD/dT) (N/m) at ``span`` (m); both 0 for span <= 0."""
        s, scalar = _as_float_array(span, "span")
        flat = s.ravel()
        t = np.zeros_like(flat)
        slope = np.zeros_like(flat)
        taut = flat > 0
        if taut.any():
            t[taut] = self._solve_tension(flat[taut])
            slope[taut] = 1.0 / self._span_and_slope(t[taut])[1]
        return _returned(t.reshape(s.shape), scalar), _returned(slope.reshape(s.shape), scalar)


#: N, F_max of Table 2 (2e7 N full scale) at 1:100 model scale (forces scale by 100^3):
#: the most a towline may carry.
TENSION_MAX = 20.0

#: The paper's towline (Table 2: 76 m, 12 kg/m, EA = 9.2e8 N) at 1:100 model scale:
#: L = 0.76 m, w = 12 * 9.81 / 1e4 = 0.011772 N/m, EA = 920 N.
MODEL_SCALE = Catenary.from_full_scale(76.0, 12.0, 9.2e8, 100.0)


class ScalarTension:
    """T(D) and dT/dD of one line, one span at a time, in plain floats: what an integrator's
    right-hand side calls thousands of times a second, where ``Catenary.tension``'s array
    machinery costs some 600 us a call. The same forms (series, closed form, logarithm) and
    the same tolerance (``_SPAN_RTOL``); Newton from the same asymptotic guess, safeguarded
    by bisection inside a bracket."""

    def __init__(self, line: Catenary) -> None:
        self.line = line
        L, w, EA = line.length, line.weight_per_length, line.axial_stiffness
        self._wl = w * L
        self._at_length = (self._wl * self._wl * EA / 24.0) ** (1.0 / 3.0)
        self._f = [float(c) for c in _F_SERIES[::-1]]
        self._q = [float(c) for c in _Q_SERIES[::-1]]

    def span_and_slope(self, t: float) -> tuple[float, float]:
        """D(T) and dD/dT at T > 0."""
        L, w, EA = self.line.length, self.line.weight_per_length, self.line.axial_stiffness
        x = self._wl / (2.0 * t)
        if x < _SERIES_BELOW:
            z = x * x
            f = 0.0
            for c in self._f:
                f = f * z + c
            q = 0.0
            for c in self._q:
                q = q * z + c
            span, q = L * f, x * x * x * q
        elif x > _LOG_ABOVE:
            a = math.log(self._wl) - math.log(t)
            span, q = (2.0 * t / w) * a, a - 1.0
        else:
            a = math.asinh(x)
            span, q = L * a / x, a - x / math.sqrt(1.0 + x * x)
        return span + t * (L / EA), (2.0 / w) * q + L / EA

    def _guess(self, span: float) -> float:
        L, EA = self.line.length, self.line.axial_stiffness
        r = span / L
        if r < 0.5:
            x = math.log(2.0 / r) / r
            return self._wl / (2.0 * (math.log(2.0 * x) / r))
        if span < L:
            return min(self._wl * math.sqrt(L / (24.0 * (L - span))), self._at_length)
        return max(EA * (span - L) / L, self._at_length)

    def __call__(self, span: float) -> tuple[float, float]:
        """(T, dT/dD) at ``span`` m; (0, 0) for a span <= 0."""
        if span <= 0.0:
            return 0.0, 0.0
        t = self._guess(span)
        d, slope = self.span_and_slope(t)
        lo, hi = (t, math.inf) if d <= span else (0.0, t)
        for _ in range(_MAX_NEWTON_STEPS):
            if abs(d - span) <= _SPAN_RTOL * span:
                return t, 1.0 / slope
            newton = t + (span - d) / slope
            if lo < newton < hi:
                t = newton
            else:
                t = 2.0 * lo if math.isinf(hi) else (0.5 * hi if lo == 0.0 else math.sqrt(lo * hi))
            d, slope = self.span_and_slope(t)
            if d < span:
                lo = t
            else:
                hi = t
            if hi <= math.nextafter(lo, math.inf):
                return t, 1.0 / slope
        raise RuntimeError(f"tension did not converge within {_MAX_NEWTON_STEPS} steps for the span {span!r} m (residual {d - span!r} m)")
