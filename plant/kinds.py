"""The plant kinds a run is made on, and the choice a setting that holds on some of them makes.

Several settings apply on one plant only by default, for reasons of their own (each
documented where it is): the ASVs' input rate weight, the object's turn margin and the
stops' easing on the coupled plant, the current estimate on the ideal one. Each names its
plants the same way, one of ``PLANT_CHOICES``, read by ``applies_on``.
"""

from __future__ import annotations

#: "ideal": the allocated tow forces delivered exactly (the paper's); "coupled": the lines
#: integrated between the vessels' real positions.
PLANT_KINDS = ("ideal", "coupled")

#: On which plants a setting applies: one plant kind, both, or none.
PLANT_CHOICES = (*PLANT_KINDS, "both", "none")


def check_plant_choice(name: str, choice: object) -> None:
    """Refuse a plant choice that is not one of PLANT_CHOICES, naming the setting (``name``)."""
    if choice not in PLANT_CHOICES:
        raise ValueError(f"{name} must be one of {PLANT_CHOICES}, got {choice!r}")


def applies_on(choice: str, plant: str) -> bool:
    """Whether a setting whose plants are ``choice`` applies on ``plant`` (one of PLANT_KINDS)."""
    return choice == "both" or choice == plant
