"""Provenance of a thresholds file: what it was calibrated from (weights, bags, gain) and
the check that an evaluation uses the weights it was calibrated with."""

from __future__ import annotations

import datetime as _dt
import os

import numpy as np

from str_dl_estimator.models import model_digest as model_sha256
from str_dl_estimator.weights import DLWeights, sha256_path

from ..core.thresholds import Thresholds


def other_weights_message(thresholds: Thresholds | None, weights_path, thresholds_path,
                          weights: DLWeights | None = None) -> str | None:
    """Why the thresholds do not belong to these weights, or None when they do (or say
    nothing about it).

    Compares the model digest (``weights_model_sha256``: lattice, gains, Wbar; not the
    creation time) when both sides have it, so identical retrained weights pass;
    otherwise the file's SHA-256 (``weights_sha256``).
    """
    if thresholds is None:
        return None
    model = thresholds.provenance.get("weights_model_sha256")
    if model and weights is not None and model_sha256(weights) == model:
        return None
    want = thresholds.provenance.get("weights_sha256")
    if not want:
        return None
    if sha256_path(weights_path) != want:
        return (f"{thresholds_path} was calibrated with weights "
                f"{thresholds.provenance.get('weights_file', '?')} (sha256 "
                f"{str(want)[:12]}...), not with {os.fspath(weights_path)}")
    return None


def now_utc() -> str:
    """The creation time written into a thresholds file (ISO 8601, seconds, UTC)."""
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def weights_record(weights_path, w: DLWeights) -> dict:
    """The weights a thresholds file was calibrated with: path, file and model digests."""
    return {"weights_file": os.fspath(weights_path),
            "weights_sha256": sha256_path(weights_path),
            "weights_model_sha256": model_sha256(w)}


def bag_record(path) -> dict:
    return {"path": path, "sha256": sha256_path(path)}


def B_for_yaml(B: np.ndarray) -> dict:
    """The (n, n) Eq. 6 gain as YAML: its diagonal when it is diagonal, else the matrix."""
    d = np.diag(B)
    if np.array_equal(B, np.diag(d)):
        return {"diag": [float(x) for x in d]}
    return {"matrix": B.tolist()}
