"""What the offline CLIs share (str_fault_monitor.cli.common): bad input of any kind is one
line ``prog: error: ...`` on stderr and exit status 2, and nothing is written."""

import pytest

from offline_data import bag, one_error_line
from str_fault_monitor.cli import calibrate as calibrate_cli
from str_fault_monitor.cli import evaluate as evaluate_cli
from str_fault_monitor.cli import report as report_cli

CASES = ["missing_bag", "no_state", "corrupt_weights", "lattice3", "missing_weights",
         "no_weights_arg"]

pytest_plugins = ["offline_fixtures"]     # wfile, thfile, bad_inputs (session)


# far_lattice (weights of a trajectory the healthy bags never visit) is an error for
# calibrate only; evaluate / report show such a run as out of domain (a result).
@pytest.mark.parametrize("tool,case", [(t, c) for t in ("calibrate", "evaluate", "report")
                                       for c in CASES] + [("calibrate", "far_lattice")])
def test_bad_input_exit_2_one_line(tool, case, wfile, thfile, bad_inputs, tmp_path, capsys):
    w, b = wfile, bag("healthy_val_01")
    if case == "missing_bag":
        b = str(tmp_path / "no_such_bag")
    elif case == "no_state":
        b = bad_inputs["nostate"]
    elif case == "corrupt_weights":
        w = bad_inputs["corrupt"]
    elif case == "lattice3":
        w = bad_inputs["lattice3"]
    elif case == "far_lattice":
        w = bad_inputs["far"]
    elif case == "missing_weights":
        w = str(tmp_path / "none.npz")
    argv = [b] + ([] if case == "no_weights_arg" else ["--weights", w])
    if tool == "calibrate":
        argv += ["-o", str(tmp_path / "th.yaml")]
    elif tool == "evaluate":
        argv += ["--thresholds", thfile]
    else:
        argv += ["-o", str(tmp_path / "fig")]
    main = {"calibrate": calibrate_cli, "evaluate": evaluate_cli, "report": report_cli}[tool].main
    assert main(argv) == 2
    err = one_error_line(capsys, tool)
    hint = {"missing_bag": "no_such_bag", "no_state": "str/state", "corrupt_weights": "corrupt",
            "lattice3": "another lattice", "far_lattice": "outside the trained domain",
            "missing_weights": "cannot open", "no_weights_arg": "--weights"}[case]
    assert hint in err
    if tool == "calibrate":
        assert not (tmp_path / "th.yaml").exists()
