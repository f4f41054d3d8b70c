"""The estimator's model, chosen once by the model file's kind.

A model file is DL averaged weights (``train``, the default: :mod:`.weights`), an ARX
residual model on delay coordinates (``train --model arx``: :mod:`.arx`), or an
input-driven output-error model (``train --model oe``: :mod:`.oe`); the last two are
marked by their ``model_kind`` key. Everything downstream (the estimator node, the
offline pipeline of calibrate / evaluate / report) loads it with :func:`load_model` and
builds its estimator with :func:`make_estimator`; every estimator gives the same outputs
(estimate, error, in_domain, one-step error), so every profile works on each.

The linear-in-parameters kinds (ARX, OE) can be refitted with the same options on other
data (:func:`refit`): calibrate's cross-fitting scores each block of the training data
with a model that did not see it.
"""

from __future__ import annotations

import os
import zipfile

import numpy as np

from . import arx, oe
from .estimator import DEFAULT_DOMAIN_FRACTION, Estimator
from .weights import DLWeights, WeightsError, load_weights, model_sha256

_LOADERS = {arx.MODEL_KIND: arx.load_arx, oe.MODEL_KIND: oe.load_oe}


def model_kind(path) -> str:
    """'dl', 'arx' or 'oe': the kind a model file declares (DL files declare none)."""
    try:
        with zipfile.ZipFile(os.fspath(path)) as zf:
            if "model_kind.npy" not in zf.namelist():
                return "dl"
            with zf.open("model_kind.npy") as fh:
                kind = np.lib.format.read_array(fh, allow_pickle=False)
    except (OSError, zipfile.BadZipFile, ValueError, EOFError):
        return "dl"                 # load_weights names what is wrong with the file
    if kind.dtype.kind != "U" or kind.shape != () or str(kind) not in _LOADERS:
        raise WeightsError(f"model file {os.fspath(path)!r}: model_kind {kind!s}: expected "
                           f"one of {sorted(_LOADERS)} (or no model_kind: DL weights)")
    return str(kind)


def load_model(path):
    """DLWeights, ARXModel or OEModel from a model file (WeightsError naming the file)."""
    kind = model_kind(path)
    return load_weights(path) if kind == "dl" else _LOADERS[kind](path)


def is_arx(model) -> bool:
    return isinstance(model, arx.ARXModel)


def is_oe(model) -> bool:
    return isinstance(model, oe.OEModel)


def is_dl(model) -> bool:
    return isinstance(model, DLWeights)


def make_estimator(model, B=None, domain_fraction: float = DEFAULT_DOMAIN_FRACTION):
    """The per-sample estimator of the model (``update``, ``reset``, ``last_mass``);
    B does not apply to the OE model (it has no feedback)."""
    if is_arx(model):
        return arx.ARXEstimator(model, B=B)
    if is_oe(model):
        return oe.OEEstimator(model)
    return Estimator(model, B=B, domain_fraction=domain_fraction)


def refit(model, segments):
    """The same kind of model with the same options, fitted on other segments (each
    (K, n)); ValueError for DL weights (a lattice is not refitted here)."""
    if is_arx(model):
        return arx.fit_arx(segments, model.ts, model.delays, model.spacing, model.ridge,
                           B=model.B, state_names=model.state_names,
                           features=model.features)
    if is_oe(model):
        return oe.fit_oe(segments, model.ts, model.delays, model.spacing, model.quadratic,
                         model.ridge, state_names=model.state_names)
    raise ValueError("DL weights cannot be refitted on part of the data; cross-fitting "
                     "needs an ARX or OE model (train --model arx|oe)")


def model_digest(model) -> str:
    """SHA-256 of what the model computes with (provenance left out)."""
    if is_arx(model):
        return arx.model_sha256(model)
    if is_oe(model):
        return oe.model_sha256(model)
    return model_sha256(model)


def describe(model) -> str:
    """One phrase saying what the model is, for logs and summaries."""
    if is_arx(model):
        return (f'ARX model, {model.delays} delays {model.spacing} sample(s) apart, '
                f'ts={model.ts:g} s')
    if is_oe(model):
        return (f'OE (input-driven) model, {model.delays} input delays {model.spacing} '
                f'sample(s) apart{", quadratic" if model.quadratic else ""}, '
                f'ts={model.ts:g} s')
    assert isinstance(model, DLWeights)
    return (f'{model.indices.size} nodes learned, lattice m={model.lattice.m}, '
            f'ts={model.ts:g} s')
