"""Provenance of a thresholds file (str_fault_monitor.offline.provenance)."""

import numpy as np

from offline_data import bag
from str_dl_estimator import weights
from str_fault_monitor.core.thresholds import load_thresholds
from str_fault_monitor.offline import provenance

pytest_plugins = ["offline_fixtures"]     # wfile, thfile, bad_inputs (session)


def test_thresholds_of_these_weights_say_nothing(wfile, thfile):
    th = load_thresholds(thfile)
    w = weights.load_weights(wfile)
    assert provenance.other_weights_message(th, wfile, thfile, w) is None
    assert provenance.other_weights_message(None, wfile, thfile, w) is None


def test_thresholds_of_other_weights_are_named(thfile, bad_inputs):
    far = bad_inputs["far"]
    msg = provenance.other_weights_message(load_thresholds(thfile), far, thfile,
                                           weights.load_weights(far))
    assert msg.startswith(f"{thfile} was calibrated with weights ") and msg.endswith(far)


def test_records(wfile):
    w = weights.load_weights(wfile)
    rec = provenance.weights_record(wfile, w)
    assert list(rec) == ["weights_file", "weights_sha256", "weights_model_sha256"]
    assert rec["weights_model_sha256"] == weights.model_sha256(w)
    assert provenance.bag_record(bag("healthy_val_01"))["path"] == bag("healthy_val_01")
    assert provenance.B_for_yaml(np.diag([0.5, 1.0])) == {"diag": [0.5, 1.0]}
    B = np.array([[1.0, 0.1], [0.0, 1.0]])
    assert provenance.B_for_yaml(B) == {"matrix": B.tolist()}
