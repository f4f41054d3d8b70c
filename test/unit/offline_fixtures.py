"""Session fixtures of the tests of the offline CLIs, loaded as a plugin by the test modules
(``pytest_plugins = ["offline_fixtures"]``), so each is built once for all of them:
``wfile`` weights trained with the pure core on healthy_train, ``thfile`` thresholds
calibrated from the dataset's calibration split, ``bad_inputs`` files that must be refused.
"""

import pathlib

import numpy as np
import pytest

from offline_data import bag
from str_dl_estimator import learning, weights
from str_dl_estimator.lattice import Lattice
from str_driver import bagio
from str_fault_monitor.cli import calibrate as calibrate_cli


@pytest.fixture(scope="session")
def wfile(tmp_path_factory):
    s = bagio.read_states(bag("healthy_train"))
    res = learning.train(s.X, s.sample_period())
    w = weights.weights_from_result(res, [bag("healthy_train")])
    path = tmp_path_factory.mktemp("w") / "w.npz"
    weights.save_weights(path, w)
    return str(path)


@pytest.fixture(scope="session")
def thfile(wfile, tmp_path_factory):
    out = tmp_path_factory.mktemp("th") / "th.yaml"
    # the dataset's calibration split: healthy_train + healthy_val_01..10
    healthy = [bag("healthy_train")] + [bag(f"healthy_val_{i:02d}") for i in range(1, 11)]
    rc = calibrate_cli.main(["--weights", wfile, *healthy, "-o", str(out)])
    assert rc == 0
    return str(out)


@pytest.fixture(scope="session")
def bad_inputs(tmp_path_factory, wfile):
    d = tmp_path_factory.mktemp("bad")
    nostate = d / "no_state_bag"
    with bagio.BagWriter(nostate) as w:
        w.add_topic(bagio.TOPIC_FAULT_INJECTION, bagio.T_FAULT_INJECTION)
        w.write(bagio.TOPIC_FAULT_INJECTION, 0, bagio.make_fault_injection(0, 0, 0))
    corrupt = d / "corrupt.npz"
    corrupt.write_bytes(pathlib.Path(wfile).read_bytes()[:500])
    X = bagio.read_states(bag("healthy_train")).X[:200]
    w3 = weights.weights_from_result(learning.train(X[:, 2:5], 0.12, m=5))
    lat3 = d / "w3.npz"
    weights.save_weights(lat3, w3)
    Xs = X + np.array([0, 0, 1.0, 1.0, 1.0])                  # a trajectory 1 m away
    wf = weights.weights_from_result(learning.train(Xs, 0.12,
                                                    lattice=Lattice.from_data(Xs, m=5)))
    far = d / "wfar.npz"
    weights.save_weights(far, wf)
    return {"nostate": str(nostate), "corrupt": str(corrupt), "lattice3": str(lat3),
            "far": str(far)}
