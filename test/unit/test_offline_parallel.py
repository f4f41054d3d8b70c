"""Many bags at once (str_fault_monitor.offline.parallel): N worker processes give the same
evaluations as one, in the order of the bags, also when the workers must be spawned (a
process with other threads) and get the weights pickled."""

import threading

from offline_data import bag
from str_dl_estimator import weights
from str_dl_estimator.forking import single_threaded
from str_fault_monitor.core.thresholds import load_thresholds
from str_fault_monitor.offline import parallel

pytest_plugins = ["offline_fixtures"]     # wfile, thfile (session)

BAGS = [bag(f"healthy_val_{i}") for i in range(11, 16)] + \
    [bag(f"{f}_trial1") for f in ("weight", "band", "tie", "motor")]


def test_spawned_workers_give_the_evaluations_of_one_process(wfile, thfile):
    w, th = weights.load_weights(wfile), load_thresholds(thfile)
    one = parallel.evaluate_bags(BAGS, w, None, th, jobs=1)
    assert len(BAGS) > parallel.BAGS_PER_TASK            # two tasks, one per worker
    stop = threading.Event()
    other = threading.Thread(target=stop.wait)
    other.start()
    try:
        assert not single_threaded()                      # so the workers are spawned
        two = parallel.evaluate_bags(BAGS, w, None, th, jobs=2)
    finally:
        stop.set()
        other.join()
    assert [e.bag for e, _ in two] == BAGS
    assert [e.as_json() for e, _ in two] == [e.as_json() for e, _ in one]
    assert all(p is None for _, p in two)
