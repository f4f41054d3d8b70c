"""End-to-end tests of the Firmata stepper backend against the emulated board.

pyfirmata2 (real client) <-> pty <-> FirmataEmulator (decodes real Firmata bytes).
Run: PYTHONPATH=src/str_driver .venv/bin/python -m pytest test/unit/test_firmata.py -q
"""

from __future__ import annotations

import math
import os
import time

import pytest
import serial

from str_driver.firmata_backend import (
    DEFAULT_PINS,
    FirmataSteppers,
    HardwareError,
    pulse_schedule,
)
from str_driver.firmata_emulator import OUTPUT, STRING_DATA, FirmataEmulator

try:
    from str_driver.reference import reference_inputs
except ImportError:  # module of another work item, may not exist yet
    reference_inputs = None

PERIOD = 0.01  # short period to keep the test fast (robot: 0.12 s)
FAST = dict(reset_wait_s=0.0, handshake_timeout_s=1.0)


def one_loop():
    """u[k] = (u1, u2) of one reference loop (120 samples) as ints."""
    if reference_inputs is not None:
        return [(int(a), int(b)) for a, b in reference_inputs(loops=1)]
    prof = [int(math.floor(19 * math.sin(math.pi * (j + 0.5) / 20) + 0.5)) for j in range(20)]
    signs = [(-1, 1), (0, -1), (0, -1), (-1, 1), (1, 0), (1, 0)]
    return [(s1 * p, s2 * p) for s1, s2 in signs for p in prof]


def mark(steppers: FirmataSteppers, text: str) -> None:
    """Send a STRING_DATA marker (ignored by StandardFirmata, recorded by the emulator)."""
    steppers.board.send_sysex(STRING_DATA, bytearray(b for c in text.encode() for b in (c, 0)))


@pytest.fixture
def emu():
    with FirmataEmulator() as e:
        yield e


def test_reference_loop_counts_match(emu):
    u = one_loop()
    assert len(u) == 120 and max(abs(v) for row in u for v in row) == 19
    t_start = time.monotonic()
    with FirmataSteppers(emu.port, **FAST) as st:
        assert st.firmata_version == (2, 5)
        assert st.firmware == "StandardFirmata.ino"
        for k, (u1, u2) in enumerate(u):
            st.command(u1, u2, PERIOD)
            mark(st, f"k={k}")
        final = emu.wait_for_marker(f"k={len(u) - 1}")
        positions = st.motor_positions
    elapsed = time.monotonic() - t_start

    s1, s2 = sum(r[0] for r in u), sum(r[1] for r in u)
    expected = {1: s1, 2: s2, 3: -s1, 4: -s2}
    assert final == expected == positions
    assert emu.pulses == expected
    # total activity, not only the net sum (a loop may close to zero)
    assert len(emu.pulse_log) == 2 * sum(abs(a) + abs(b) for a, b in u)

    # per-sample counts, from the markers that delimit the samples in the stream
    snaps = dict(emu.markers)
    prev = {m: 0 for m in DEFAULT_PINS}
    for k, (u1, u2) in enumerate(u):
        now = snaps[f"k={k}"]
        assert {m: now[m] - prev[m] for m in now} == {1: u1, 2: u2, 3: -u1, 4: -u2}, k
        prev = now

    # all eight motor pins explicitly configured as OUTPUT, no protocol anomaly
    configured = dict(emu.mode_history)
    for step, dirp in DEFAULT_PINS.values():
        assert configured[step] == OUTPUT and configured[dirp] == OUTPUT
    assert emu.errors == []
    assert elapsed < 10.0


def test_pulses_spread_and_interleaved(emu):
    with FirmataSteppers(emu.port, **FAST) as st:
        t0 = time.monotonic()
        st.command(19, -5, 0.12)  # robot period: must return within it
        took = time.monotonic() - t0
        mark(st, "done")
        emu.wait_for_marker("done")
    assert 0.5 * 0.06 < took < 0.12  # spread over ~pulse_fraction * Ts
    order = [m for _t, m, _s in emu.pulse_log]
    assert emu.pulses == {1: 19, 2: -5, 3: -19, 4: 5}
    # motor 2's five pulses sit between motor 1's, not after them
    first1, last1 = order.index(1), len(order) - 1 - order[::-1].index(1)
    idx2 = [i for i, m in enumerate(order) if m == 2]
    assert first1 < idx2[0] and idx2[-1] < last1
    # the 19 pulses of motor 1 cover most of the 60 ms window
    times1 = [t for t, m, _s in emu.pulse_log if m == 1]
    assert times1[-1] - times1[0] > 0.03


def test_pulse_schedule():
    sched = pulse_schedule({1: 4, 2: 2, 3: 4, 4: 0}, 1.0)
    assert sched == [(0.125, [1, 3]), (0.375, [1, 2, 3]), (0.625, [1, 3]), (0.875, [1, 2, 3])]
    assert pulse_schedule({1: 0, 2: 0, 3: 0, 4: 0}, 1.0) == []
    # any mix: at most max(counts) instants, every motor gets all its pulses, spread
    for n1, n2 in [(19, 18), (19, 5), (1, 19), (7, 3)]:
        sched = pulse_schedule({1: n1, 2: n2, 3: n1, 4: n2}, 0.06)
        assert len(sched) == max(n1, n2)
        for m, n in ((1, n1), (2, n2)):
            times = [t for t, ms in sched if m in ms]
            assert len(times) == n and times[0] < 0.06 / n and times[-1] > 0.06 * (1 - 1 / n)


def test_wire_time_fits_the_window_at_57600():
    st = FirmataSteppers("/dev/null")  # not connected: pure computation
    for u in [(19, 19), (19, -18), (-19, 1), (0, 19)]:
        assert st.wire_time_s(*u) <= 0.5 * 0.12


def test_custom_pins_and_polarity():
    pins = {1: (2, 3), 2: (12, 13), 3: (6, 7), 4: (4, 5)}
    pull = {1: 0, 2: 1, 3: 1, 4: 0}
    with FirmataEmulator(pins=pins, dir_pull_level=pull) as emu:
        with FirmataSteppers(emu.port, pins=pins, dir_pull_level=pull, **FAST) as st:
            st.command(3, -2, PERIOD)
            st.command(-1, 4, PERIOD)
            mark(st, "end")
            assert emu.wait_for_marker("end") == {1: 2, 2: 2, 3: -2, 4: -2}
            levels = emu.pin_levels
        # dir levels of the last command: motor 1 pulled -> its pull level is 0 ...
        assert levels[3] == 1 and levels[13] == 1  # motor 1 released (pull=0), motor 2 pulled
        assert all(levels[s] == 0 for s, _d in pins.values())


def test_close_leaves_step_pins_low_and_refuses_commands(emu):
    st = FirmataSteppers(emu.port, **FAST).connect()
    st.command(2, 2, PERIOD)
    st.close()
    st.close()  # idempotent
    time.sleep(0.05)
    assert all(emu.pin_levels[s] == 0 for s, _d in DEFAULT_PINS.values())
    with pytest.raises(HardwareError):
        st.command(1, 0, PERIOD)


def test_missing_port_names_the_port():
    port = "/dev/ttyNO_SUCH_ARDUINO"
    t0 = time.monotonic()
    with pytest.raises(HardwareError, match="ttyNO_SUCH_ARDUINO.*does not exist"):
        FirmataSteppers(port).connect()  # default reset wait: must fail before it
    assert time.monotonic() - t0 < 1.0


def test_busy_port(emu):
    with serial.Serial(emu.port, exclusive=True):
        with pytest.raises(HardwareError, match=f"{emu.port} is busy"):
            FirmataSteppers(emu.port, **FAST).connect()


def test_second_instance_is_busy(emu):
    with FirmataSteppers(emu.port, **FAST):
        with pytest.raises(HardwareError, match="busy"):
            FirmataSteppers(emu.port, **FAST).connect()


def test_no_firmata_answer():
    with FirmataEmulator(responsive=False) as emu:
        with pytest.raises(HardwareError, match=f"no Firmata answer on {emu.port}"):
            FirmataSteppers(emu.port, reset_wait_s=0.0, handshake_timeout_s=0.2).connect()


def test_port_vanishing_mid_run(emu):
    st = FirmataSteppers(emu.port, **FAST).connect()
    u = one_loop()
    for u1, u2 in u[:10]:
        st.command(u1, u2, PERIOD)
    emu.vanish()
    assert not os.path.exists(emu.port)
    with pytest.raises(HardwareError, match=f"{emu.port} lost"):
        for u1, u2 in u[10:20]:  # the first one already fails
            st.command(u1, u2, PERIOD)
    assert st.failed
    with pytest.raises(HardwareError, match="unusable"):
        st.command(0, 0, PERIOD)
    st.close()  # safe after the loss
    st.close()


def test_vanish_detected_on_zero_command(emu):
    st = FirmataSteppers(emu.port, **FAST).connect()
    emu.vanish()
    with pytest.raises(HardwareError, match="lost"):
        st.command(0, 0, PERIOD)
    st.close()


def test_bad_arguments(emu):
    with pytest.raises(ValueError):
        FirmataSteppers(emu.port, pins={1: (10, 11), 2: (10, 9), 3: (6, 7), 4: (4, 5)})
    with pytest.raises(ValueError):
        FirmataSteppers(emu.port, pins={1: (0, 1), 2: (8, 9), 3: (6, 7), 4: (4, 5)})
    with pytest.raises(ValueError):
        FirmataSteppers(emu.port, pulse_fraction=0)
    with FirmataSteppers(emu.port, **FAST) as st:
        with pytest.raises(ValueError):
            st.command(1.5, 0, PERIOD)
        with pytest.raises(HardwareError, match="not connected"):
            FirmataSteppers(emu.port).command(1, 1, PERIOD)


def test_emulator_answers_queries(emu):
    """The emulator answers the queries pyfirmata2 can send (auto-setup path)."""
    with serial.Serial(emu.port, 57600, timeout=0.5) as sp:
        sp.write(bytes([0xF9]))
        assert sp.read(3) == bytes([0xF9, 2, 5])
        sp.write(bytes([0xF0, 0x6B, 0xF7]))  # CAPABILITY_QUERY
        resp = bytearray(sp.read(2))
        while resp[-1] != 0xF7:
            resp += sp.read(1)
        assert resp[:2] == bytes([0xF0, 0x6C]) and resp.count(0x7F) == 20
        sp.write(bytes([0xF0, 0x69, 0xF7]))  # ANALOG_MAPPING_QUERY
        assert sp.read(23) == bytes([0xF0, 0x6A] + [0x7F] * 14 + list(range(6)) + [0xF7])
        sp.write(bytes([0xF4, 13, 1, 0x91, 0x20, 0x00, 0xF0, 0x6D, 13, 0xF7]))
        assert sp.read(6) == bytes([0xF0, 0x6E, 13, 1, 1, 0xF7])
        sp.write(bytes([0x05]))  # stray data byte is recorded, not fatal
        sp.write(bytes([0xF9]))
        assert sp.read(3) == bytes([0xF9, 2, 5])
    assert any("stray" in e for e in emu.errors)
