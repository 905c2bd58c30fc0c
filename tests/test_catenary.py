"""The towline model (paper eq. 6): the elastic catenary and its inverse T(D)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from cfot.plant.catenary import MODEL_SCALE, Catenary

LINE = MODEL_SCALE

# Spans from very slack (5 cm of a 76 cm line) to stretched by 18 %, dense near D = L
# where the line turns from sagging to stretching.
SPANS = np.unique(
    np.concatenate(
        [
            np.linspace(0.05, 0.9, 171),
            LINE.length + np.array([-1e-2, -1e-3, -1e-4, -1e-5, -1e-7, 0.0, 1e-7, 1e-5, 1e-4, 1e-3, 1e-2]),
        ]
    )
)
# Tensions over every branch of the evaluation: w L / (2T) from ~1e11 (log form) through
# ~1 (asinh) to ~1e-7 (series).
TENSIONS = np.geomspace(1e-13, 1e4, 200)


def test_span_of_tension_recovers_the_span():
    """Solving D(T) = D and evaluating D at the answer gives D back, slack to taut."""
    tension = LINE.tension(SPANS)
    np.testing.assert_allclose(LINE.span(tension), SPANS, rtol=1e-12, atol=0.0)


@pytest.mark.parametrize("span", [1e-12, 1e-6, 1e-3, 2.0, 10.0, 1e6])
def test_inverse_converges_at_extreme_spans(span):
    """Far outside the operating range the solver still converges (bounded loops)."""
    tension = LINE.tension(span)
    assert tension > 0.0
    assert LINE.span(tension) == pytest.approx(span, rel=1e-12, abs=0.0)


def test_tension_increases_with_span():
    """A longer span always pulls harder: T(D) is strictly increasing."""
    spans = np.linspace(0.01, 0.9, 2001)
    assert np.all(np.diff(LINE.tension(spans)) > 0.0)


def test_span_increases_with_tension():
    """D(T) is strictly increasing, which is what makes the inverse unique."""
    assert np.all(np.diff(LINE.span(TENSIONS)) > 0.0)
    assert np.all(LINE.span_slope(TENSIONS) > 0.0)


def test_span_slope_matches_finite_differences():
    """dD/dT against central differences, on every branch of the evaluation."""
    h = 1e-5 * TENSIONS
    numeric = (LINE.span(TENSIONS + h) - LINE.span(TENSIONS - h)) / (2.0 * h)
    np.testing.assert_allclose(LINE.span_slope(TENSIONS), numeric, rtol=1e-7)


def test_tension_slope_matches_finite_differences():
    """dT/dD from tension_and_slope against central differences of T(D)."""
    spans = SPANS[np.abs(SPANS - LINE.length) > 2e-5]  # keep D +- h on one side of L
    h = 1e-6 * spans
    numeric = (LINE.tension(spans + h) - LINE.tension(spans - h)) / (2.0 * h)
    tension, slope = LINE.tension_and_slope(spans)
    np.testing.assert_allclose(tension, LINE.tension(spans), rtol=0.0, atol=0.0)
    np.testing.assert_allclose(slope, numeric, rtol=1e-5)
    np.testing.assert_allclose(slope * LINE.span_slope(tension), 1.0, rtol=1e-14)


def test_very_taut_line_stretches_like_a_spring():
    """At large tension the sag vanishes: D = L (1 + T/EA) - w^2 L^3 / (24 T^2) + ..."""
    L, w, EA = LINE.length, LINE.weight_per_length, LINE.axial_stiffness
    tension = np.array([1e2, 1e3, 1e4, 1e6])
    elastic = L * (1.0 + tension / EA)
    sag = w**2 * L**3 / (24.0 * tension**2)
    np.testing.assert_allclose(LINE.span(tension), elastic - sag, rtol=1e-13)
    np.testing.assert_allclose(LINE.span_slope(tension), L / EA, rtol=1e-5)


def test_slack_line_hangs_with_ends_together():
    """As T -> 0 the ends meet: D ~ (2T/w) log(w L / T) + T L / EA -> 0, and D(0) = 0."""
    L, w, EA = LINE.length, LINE.weight_per_length, LINE.axial_stiffness
    tension = np.array([1e-300, 1e-100, 1e-30, 1e-15])
    span = LINE.span(tension)
    expected = (2.0 * tension / w) * np.log(w * L / tension) + tension * L / EA
    np.testing.assert_allclose(span, expected, rtol=1e-12)
    assert np.all(span < 1e-10)
    assert LINE.span(0.0) == 0.0
    assert LINE.span_slope(0.0) == math.inf


def test_inextensible_line_is_the_classical_catenary():
    """With EA -> inf the half arc length a sinh(D / 2a), a = T/w, is L/2."""
    line = Catenary(length=0.76, weight_per_length=0.011772, axial_stiffness=1e300)
    tension = np.geomspace(1e-4, 1.0, 50)
    a = tension / line.weight_per_length
    arc_length = 2.0 * a * np.sinh(line.span(tension) / (2.0 * a))
    np.testing.assert_allclose(arc_length, line.length, rtol=1e-12)


def test_froude_scaling_maps_full_scale_spans():
    """The model line under T / lam^3 spans the full-scale line's span under T, / lam."""
    factor = 100.0
    full = Catenary.from_full_scale(76.0, 12.0, 9.2e8, 1.0)
    tension_full = np.array([1e2, 1e4, 1e6, 1e7, 2e7])  # N, up to F_max
    np.testing.assert_allclose(MODEL_SCALE.span(tension_full / factor**3), full.span(tension_full) / factor, rtol=1e-13)


def test_model_scale_towline():
    """Table 2's towline at 1:100, and the stiff range D_H in [0.74, 0.77] m of NOTES."""
    assert MODEL_SCALE.length == pytest.approx(0.76, rel=1e-15)
    assert MODEL_SCALE.weight_per_length == pytest.approx(12.0 * 9.81 / 1e4, rel=1e-15)
    assert MODEL_SCALE.axial_stiffness == pytest.approx(920.0, rel=1e-15)
    assert 0.005 < MODEL_SCALE.tension(0.74) < 0.02
    assert 11.0 < MODEL_SCALE.tension(0.77) < 13.0
    # Within F_max = 20 N over the whole operating range.
    assert MODEL_SCALE.tension(0.77) < 20.0


def test_non_positive_span_gives_a_slack_line():
    tension, slope = LINE.tension_and_slope(np.array([-1.0, 0.0, 0.5]))
    assert tension[0] == tension[1] == 0.0 and tension[2] > 0.0
    assert slope[0] == slope[1] == 0.0 and slope[2] > 0.0
    assert LINE.tension(-0.3) == 0.0


@pytest.mark.parametrize("name", [f.name for f in dataclasses.fields(Catenary)])
@pytest.mark.parametrize("bad", [0.0, -1.0, math.nan, math.inf, "1.0"])
def test_invalid_field_is_named(name, bad):
    values = {"length": 0.76, "weight_per_length": 0.0118, "axial_stiffness": 920.0}
    values[name] = bad
    with pytest.raises(ValueError, match=name):
        Catenary(**values)


@pytest.mark.parametrize("name", ["length_factor", "g"])
def test_invalid_scaling_is_named(name):
    arguments = {"length_factor": 100.0, "g": 9.81}
    arguments[name] = -1.0
    with pytest.raises(ValueError, match=name):
        Catenary.from_full_scale(76.0, 12.0, 9.2e8, **arguments)


def test_invalid_arguments_are_named():
    with pytest.raises(ValueError, match="tension"):
        LINE.span(-1.0)
    with pytest.raises(ValueError, match="tension"):
        LINE.span_slope(np.array([0.1, -0.1]))
    with pytest.raises(ValueError, match="span"):
        LINE.tension(math.nan)
    with pytest.raises(ValueError, match="span"):
        LINE.tension_and_slope(np.array([0.7, math.inf]))


def test_arrays_keep_their_shape_and_scalars_stay_scalars():
    spans = np.linspace(0.7, 0.78, 12).reshape(3, 4)
    tension = LINE.tension(spans)
    assert tension.shape == (3, 4)
    np.testing.assert_array_equal(tension[1], LINE.tension(spans[1]))
    assert LINE.span(tension).shape == (3, 4)
    assert LINE.span_slope(tension).shape == (3, 4)
    pair = LINE.tension_and_slope(spans)
    assert pair[0].shape == pair[1].shape == (3, 4)
    assert isinstance(LINE.tension(0.75), float)
    assert isinstance(LINE.span(1.0), float)
    assert all(isinstance(value, float) for value in LINE.tension_and_slope(0.75))
