"""The estimator's model, chosen once by the model file's kind.

A model file is either DL averaged weights (``train``, the default: :mod:`.weights`) or
an ARX residual model on delay coordinates (``train --model arx``: :mod:`.arx`, marked
by its ``model_kind`` key). Everything downstream (the estimator node, the offline
pipeline of calibrate / evaluate / report) loads it with :func:`load_model` and builds its
estimator with :func:`make_estimator`; both estimators give the same outputs
(estimate, error, in_domain, one-step error), so every profile works on either.
"""

from __future__ import annotations

from . import arx
from .estimator import DEFAULT_DOMAIN_FRACTION, Estimator
from .weights import DLWeights, load_weights, model_sha256


def load_model(path):
    """DLWeights or ARXModel from a model file (WeightsError naming the file)."""
    return arx.load_arx(path) if arx.is_arx_file(path) else load_weights(path)


def is_arx(model) -> bool:
    return isinstance(model, arx.ARXModel)


def make_estimator(model, B=None, domain_fraction: float = DEFAULT_DOMAIN_FRACTION):
    """The per-sample estimator of the model (``update``, ``reset``, ``last_mass``)."""
    if is_arx(model):
        return arx.ARXEstimator(model, B=B)
    return Estimator(model, B=B, domain_fraction=domain_fraction)


def model_digest(model) -> str:
    """SHA-256 of what the model computes with (provenance left out)."""
    return arx.model_sha256(model) if is_arx(model) else model_sha256(model)


def describe(model) -> str:
    """One phrase saying what the model is, for logs and summaries."""
    if is_arx(model):
        return (f'ARX model, {model.delays} delays {model.spacing} sample(s) apart, '
                f'ts={model.ts:g} s')
    assert isinstance(model, DLWeights)
    return (f'{model.indices.size} nodes learned, lattice m={model.lattice.m}, '
            f'ts={model.ts:g} s')
