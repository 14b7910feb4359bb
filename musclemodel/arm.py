"""Arm anthropometry of the chain's arms and of the bent-arm reach (docs/architecture.md, "Multibody chain").

Segment lengths as fractions of body height (Drillis & Contini 1966, as tabulated in Winter 2009,
Biomechanics and Motor Control of Human Movement, 4th ed., Fig. 4.1); centre-of-mass positions as fractions
of segment length from the proximal joint (Dempster 1955 via Winter 2009, Table 4.1); mass fractions of
body mass (Plagenhoef 1983, male; shared/data/README.md).
"""

from __future__ import annotations

UPPER_ARM_LENGTH_PER_HEIGHT = 0.186
FOREARM_LENGTH_PER_HEIGHT = 0.146
HAND_LENGTH_PER_HEIGHT = 0.108
UPPER_ARM_COM_FRACTION = 0.436
FOREARM_COM_FRACTION = 0.430
HAND_COM_FRACTION = 0.506
UPPER_ARM_MASS_FRACTION = 0.0325
FOREARM_MASS_FRACTION = 0.0187
HAND_MASS_FRACTION = 0.0065

# Shoulder (glenohumeral) centre when the arms are not at the sides in the CT: acromion height 0.818 H and
# hip (greater trochanter) height 0.530 H above the floor, biacromial breadth 0.259 H (Drillis & Contini
# 1966 via Winter 2009, Fig. 4.1); the arm as a rod of radius ARM_RADIUS_M for its inertia (assumption).
SHOULDER_ABOVE_HIP_PER_HEIGHT = 0.288
SHOULDER_HALF_BREADTH_PER_HEIGHT = 0.1295
ARM_RADIUS_M = 0.04


def arm_com_and_grip_m(height_m: float) -> tuple[float, float]:
    """Shoulder-to-COM and shoulder-to-grip distances (m) of a hanging arm of a person ``height_m`` tall."""
    lu = UPPER_ARM_LENGTH_PER_HEIGHT * height_m
    lf = FOREARM_LENGTH_PER_HEIGHT * height_m
    lh = HAND_LENGTH_PER_HEIGHT * height_m
    d_upper = UPPER_ARM_COM_FRACTION * lu
    d_fore = lu + FOREARM_COM_FRACTION * lf
    d_hand = lu + lf + HAND_COM_FRACTION * lh
    m = UPPER_ARM_MASS_FRACTION + FOREARM_MASS_FRACTION + HAND_MASS_FRACTION
    d_com = (UPPER_ARM_MASS_FRACTION * d_upper + FOREARM_MASS_FRACTION * d_fore + HAND_MASS_FRACTION * d_hand) / m
    return d_com, d_hand
