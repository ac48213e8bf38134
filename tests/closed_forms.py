"""Independent closed forms from the seed, typed in by hand: test oracles only."""

import numpy as np


def forward_2_68(x, u, m, J, L, r):
    """Seed eq. 2.68 (mass centre on the axle)."""
    _, _, phi, v, w = x
    tr, tl = u
    return np.array([v * np.cos(phi), v * np.sin(phi), w, (tr + tl) / (m * r), L * (tr - tl) / (2 * J * r)])


def inverse_2_69(dv, dw, m, J, L, r):
    """Seed eq. 2.69."""
    return np.array([dv * m * r / 2 + dw * J * r / L, dv * m * r / 2 - dw * J * r / L])


def forward_2_70(x, u, m, J, L, r, d):
    """Seed eq. 2.70 (mass-centre coordinates)."""
    _, _, phi, v, w = x
    tr, tl = u
    den = m * d**2 + J
    return np.array([
        v * np.cos(phi) - w * d * np.sin(phi),
        v * np.sin(phi) + w * d * np.cos(phi),
        w,
        d * w**2 + (tr + tl) / (m * r),
        -d * w * v * m / den + L * (tr - tl) / (2 * r * den),
    ])


def inverse_example_2_11(v, w, dv, dw, m, J, L, r, d):
    """Torque formula of Example 2.11 / Listing 2.3, lines 22-23."""
    a = r * (dv * m - d * w * m * w) / 2
    b = r * (dw * (m * d**2 + J) + d * w * m * v) / L
    return np.array([a + b, a - b])
