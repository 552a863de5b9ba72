"""Unit conversions used only at the CAN and CLI boundary (SI inside)."""

import math

RPM_PER_RAD_S = 60.0 / (2.0 * math.pi)
RAD_S_PER_RPM = 2.0 * math.pi / 60.0
PA_PER_KPA = 1000.0
PA_PER_BAR = 1.0e5
NM_PER_LBFT = 1.3558179483314004


def rpm_to_rad_s(rpm: float) -> float:
    """Convert RPM to rad/s."""
    return rpm * RAD_S_PER_RPM


def rad_s_to_rpm(rad_s: float) -> float:
    """Convert rad/s to RPM."""
    return rad_s * RPM_PER_RAD_S
