"""Headings: continuous (unwrapped) degrees inside, wrapped only on the wire (the wire's
wrapping lives in ``gcs_ilc.link.wire``)."""

from __future__ import annotations

import numpy as np


def unwrap_against(heading_wrapped_deg, reference_deg) -> np.ndarray:
    """Continuous heading from a wrapped record: successive samples are joined by their
    shortest turn (NaN gaps are bridged), and the whole record is shifted by a multiple of
    360 deg so that its first sample lies within 180 deg of the reference there. Tracking
    errors may exceed 180 deg; a turn of more than 180 deg between two samples may not."""
    h = np.asarray(heading_wrapped_deg, dtype=float)
    r = np.asarray(reference_deg, dtype=float)
    if h.shape != r.shape:
        raise ValueError(
            f"heading and reference must have the same shape, got {h.shape}, {r.shape}"
        )
    out = np.full_like(h, np.nan)
    ok = np.flatnonzero(np.isfinite(h))
    if ok.size == 0:
        return out
    steps = np.diff(h[ok])
    steps = steps - 360.0 * np.round(steps / 360.0)
    cont = h[ok[0]] + np.concatenate([[0.0], np.cumsum(steps)])
    cont = cont + 360.0 * np.round((r[ok[0]] - cont[0]) / 360.0)
    out[ok] = cont
    return out
