"""Pure-Python physical simulator of the tendon-driven Soft Trunk Robot (STR).

No ROS imports: numpy only.  See ``src/str_driver/SIMULATOR.md`` for the model,
the parameter values, the fault defaults and why those magnitudes are
physically plausible.

Frame (REP 103, metres): origin at the centre of the top base, ``z`` along the
trunk axis pointing DOWN (so the straight trunk's tip is at z = +0.300 m),
``x``/``y`` across the motor pairs.  The strings go down the periphery at 90
degrees apart: string/motor 1 at +y, 2 at +x, 3 at -y, 4 at -x.  Pulling
string 1 bends the trunk toward +y (pair 1 bends on the y axis), pulling
string 2 toward +x (pair 2 bends on the x axis).

Model in one paragraph: six rigid segments (one flattened silicone sphere
each, tapering to the tip) hang from the base, joined by elastic silicone
necks (two bending angles per joint, linear bending stiffness and viscous
damping).  Generalised coordinates are the absolute tilt vectors of the
segments; the kinematics (tip position, gravity potential) are exact for these
coordinates, the inertia is linearised about the hanging pose (constant mass
matrix).  Each string's path length through the retainer holes changes by
``-r_i * (e_k . bend_i)`` at joint i (small per-joint angles); its tension is
``k_s * max(0, stretch)`` with ``stretch = s0 + g * motor_steps - dlength``
(elastic string + silicone, pulls but never pushes).  Integration: a linearly
implicit trapezoidal rule (Rosenbrock, gamma = 1/2) with the exact tangent of
the linear parts and of the current string active set; it is A-stable and has
no numerical damping, so the residual oscillation is the physical one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numpy as np

from .reference import (PEAK_STEPS, SAMPLES_PER_MOVE, reference_inputs,
                        start_positions)

__all__ = [
    "FAULT_NONE", "FAULT_WEIGHT", "FAULT_ELASTIC_BAND", "FAULT_CABLE_TIE",
    "FAULT_MOTOR_SHUTDOWN", "FAULT_NAMES", "FAULT_KINDS", "DEFAULT_MAGNITUDE",
    "DEFAULT_LOCATION", "parse_fault_kind", "parse_fault", "fault_from", "fault_name",
    "validate_fault", "describe_fault", "TrunkParams", "Fault",
    "TrunkSimulator", "SimRun", "simulate_run", "N_SEGMENTS",
]

# --------------------------------------------------------------------------
# Fault kinds
# --------------------------------------------------------------------------
FAULT_NONE = 0
FAULT_WEIGHT = 1
FAULT_ELASTIC_BAND = 2
FAULT_CABLE_TIE = 3
FAULT_MOTOR_SHUTDOWN = 4

#: short names (used in bag names)
FAULT_NAMES = {FAULT_WEIGHT: "weight", FAULT_ELASTIC_BAND: "band",
               FAULT_CABLE_TIE: "tie", FAULT_MOTOR_SHUTDOWN: "motor"}
FAULT_KINDS = (FAULT_NONE, FAULT_WEIGHT, FAULT_ELASTIC_BAND, FAULT_CABLE_TIE,
               FAULT_MOTOR_SHUTDOWN)

_FAULT_ALIASES = {
    "none": FAULT_NONE, "healthy": FAULT_NONE, "fault_none": FAULT_NONE,
    "weight": FAULT_WEIGHT, "fault_weight": FAULT_WEIGHT,
    "band": FAULT_ELASTIC_BAND, "elastic_band": FAULT_ELASTIC_BAND,
    "fault_elastic_band": FAULT_ELASTIC_BAND,
    "tie": FAULT_CABLE_TIE, "cable_tie": FAULT_CABLE_TIE,
    "fault_cable_tie": FAULT_CABLE_TIE,
    "motor": FAULT_MOTOR_SHUTDOWN, "motor_shutdown": FAULT_MOTOR_SHUTDOWN,
    "fault_motor_shutdown": FAULT_MOTOR_SHUTDOWN,
}

#: default magnitude per kind (units in the Fault docstring)
DEFAULT_MAGNITUDE = {
    FAULT_WEIGHT: 0.050,        # kg hung from the tip
    FAULT_ELASTIC_BAND: 15.0,   # N/m band stiffness
    FAULT_CABLE_TIE: 1.0,       # fraction of the string pull captured by the tie
    FAULT_MOTOR_SHUTDOWN: 1.0,  # fraction of the string tension lost
}
#: largest accepted magnitude per kind (a physical range, stated; the simulator stays
#: finite up to these): a 1 kg weight (20x the default) already bends the trunk to its
#: limit, a 500 N/m band is ~33x the default; the fractions are at most 1.
MAX_MAGNITUDE = {
    FAULT_WEIGHT: 1.0,          # kg
    FAULT_ELASTIC_BAND: 500.0,  # N/m
    FAULT_CABLE_TIE: 1.0,
    FAULT_MOTOR_SHUTDOWN: 1.0,
}
#: default location per kind (sphere index 1..6, or motor number 1..4)
DEFAULT_LOCATION = {
    FAULT_WEIGHT: 6,            # hung from the tip (bottom of sphere 6)
    FAULT_ELASTIC_BAND: 4,      # band looped around the 4th sphere
    FAULT_CABLE_TIE: 3,         # strings bound to the 3rd sphere
    FAULT_MOTOR_SHUTDOWN: 3,    # motor 3 unplugged
}
#: elastic band anchor, relative to the band's sphere centre in the straight
#: pose (m): beside the trunk on the +x (motor 2) side, same height.
BAND_ANCHOR_OFFSET = (0.090, 0.0, 0.0)
#: elastic band rest length (m); at the straight pose it is stretched 40 mm.
BAND_REST_LENGTH = 0.050


def fault_from(name, onset_step: int, magnitude: float | None = None,
               location: int | None = None) -> Fault | None:
    """The Fault a name (:func:`parse_fault_kind`) and its onset describe; None for none/healthy.
    magnitude / location None: the documented defaults of that kind."""
    kind = parse_fault_kind(name)
    if kind == FAULT_NONE:
        return None
    return Fault(kind=kind, onset_step=onset_step, magnitude=magnitude, location=location)


def parse_fault_kind(value) -> int:
    """Fault kind from a number (0..4, int or digit string) or a name.

    Names (case-insensitive): none/healthy, weight, band/elastic_band,
    tie/cable_tie, motor/motor_shutdown (also with a ``fault_`` prefix).
    Raises ValueError for anything else.
    """
    if isinstance(value, (bool, np.bool_)):
        raise ValueError(f"unknown fault kind {value!r}")
    if isinstance(value, (int, np.integer)):
        kind = int(value)
    elif isinstance(value, (float, np.floating)) and float(value).is_integer():
        kind = int(value)
    elif isinstance(value, str):
        key = value.strip().lower()
        if key.isdigit():
            kind = int(key)
        elif key in _FAULT_ALIASES:
            return _FAULT_ALIASES[key]
        else:
            raise ValueError(
                f"unknown fault kind {value!r}; expected one of "
                f"{sorted(_FAULT_ALIASES)} or a number 0..4")
    else:
        raise ValueError(f"unknown fault kind {value!r}")
    if kind not in FAULT_KINDS:
        raise ValueError(f"unknown fault kind {value!r}; valid kinds are 0..4 "
                         f"(0 none, {FAULT_NAMES})")
    return kind


#: alias of :func:`parse_fault_kind`
parse_fault = parse_fault_kind


def fault_name(kind) -> str:
    """Short name of a kind ('none' for 0)."""
    kind = parse_fault_kind(kind)
    return FAULT_NAMES.get(kind, "none")


# --------------------------------------------------------------------------
# Parameters
# --------------------------------------------------------------------------
N_SEGMENTS = 6
N_STRINGS = 4
#: longest internal integration step (s) when ``substeps`` is not given
MAX_SUBSTEP = 0.015
#: samples of measurement noise drawn (and kept) at a time
NOISE_CHUNK = 1024
#: unit vectors (x, y) of the strings / motors 1..4 on the periphery
STRING_DIRECTIONS = ((0.0, 1.0), (1.0, 0.0), (0.0, -1.0), (-1.0, 0.0))


def _neck_stiffness(neck_radius_mm, e_mod=0.6e6, neck_len=0.012):
    """Bending stiffness E*I/l of a solid silicone neck (N m / rad)."""
    return tuple(e_mod * math.pi * (r * 1e-3) ** 4 / 4.0 / neck_len
                 for r in neck_radius_mm)


_NECK_RADIUS_MM = (10.0, 9.2, 8.4, 7.6, 6.8, 6.0)
_K_JOINT = _neck_stiffness(_NECK_RADIUS_MM)
_DAMP_TIME = 0.030  # s: joint damping = _DAMP_TIME * joint stiffness


@dataclass(frozen=True)
class TrunkParams:
    """Physical parameters of the trunk (SI units).  Index 0 = top.

    Segment i spans joint i (its top, joint 1 = base plate) to joint i+1 (the
    retainer below sphere i; the tip for i = 6); the sphere centre is
    ``com_fraction * seg_length`` below joint i.
    """

    #: segment (sphere pitch) lengths, m; sum 0.300 m
    seg_length: tuple = (0.060, 0.055, 0.051, 0.047, 0.045, 0.042)
    #: flattened-sphere outer radii, m (used for the inertia only)
    sphere_radius: tuple = (0.030, 0.027, 0.024, 0.021, 0.018, 0.015)
    #: segment masses (silicone sphere + retainer), kg; total 0.225 kg
    seg_mass: tuple = (0.062, 0.050, 0.040, 0.031, 0.024, 0.018)
    #: sphere centre position along the segment (fraction of its length)
    com_fraction: float = 0.5
    #: flattened sphere height as a fraction of the pitch (inertia only)
    sphere_flatness: float = 0.8
    #: radial distance of the string holes at joint i (base plate, retainers), m
    string_radius: tuple = (0.026, 0.024, 0.021, 0.018, 0.016, 0.014)
    #: bending stiffness of joint i, N m/rad (E = 0.6 MPa silicone neck,
    #: radius 10 -> 6 mm, 12 mm long: E*pi*r^4/4/l)
    joint_stiffness: tuple = _K_JOINT
    #: viscous bending damping of joint i, N m s/rad
    joint_damping: tuple = tuple(_DAMP_TIME * k for k in _K_JOINT)
    #: effective axial stiffness of each string path, N/m (strings 1..4)
    string_stiffness: tuple = (80.0, 80.0, 80.0, 80.0)
    #: pretension of each string in the straight pose with motors at 0, N
    pretension: tuple = (0.40, 0.40, 0.40, 0.40)
    #: string length reeled in per motor step, m/step (motors 1..4)
    step_length: tuple = (1.2e-4, 1.2e-4, 1.2e-4, 1.2e-4)
    #: gravitational acceleration, m/s^2 (acts along +z)
    gravity: float = 9.81

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            arr = np.asarray(v, dtype=np.float64)
            want = {"string_stiffness": 4, "pretension": 4, "step_length": 4}
            n = want.get(f.name, N_SEGMENTS)
            if arr.ndim == 1 and arr.shape[0] != n:
                raise ValueError(f"TrunkParams.{f.name} needs {n} values, got {arr.shape[0]}")
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"TrunkParams.{f.name} must be finite, got {v!r}")
            if f.name != "gravity" and np.any(arr < 0):
                raise ValueError(f"TrunkParams.{f.name} must be >= 0, got {v!r}")
            if arr.ndim == 1:
                object.__setattr__(self, f.name, tuple(float(x) for x in arr))
        if min(self.seg_length) <= 0 or min(self.seg_mass) <= 0:
            raise ValueError("segment lengths and masses must be > 0")

    @property
    def total_length(self) -> float:
        return float(sum(self.seg_length))

    @property
    def total_mass(self) -> float:
        return float(sum(self.seg_mass))

    def varied(self, rng: np.random.Generator, rel_std: float = 0.02) -> "TrunkParams":
        """A trial-to-trial variant: independent multiplicative factors
        ``1 + rel_std * N(0, 1)`` (clipped to +-3 sigma) on every element of
        the masses, joint stiffnesses, joint damping, string stiffnesses,
        pretensions and steps-to-length gains.  Geometry is kept (same robot).
        """
        if not (math.isfinite(rel_std) and rel_std >= 0):
            raise ValueError(f"rel_std must be finite and >= 0, got {rel_std!r}")
        out = {}
        for name in ("seg_mass", "joint_stiffness", "joint_damping",
                     "string_stiffness", "pretension", "step_length"):
            v = np.asarray(getattr(self, name))
            z = np.clip(rng.standard_normal(v.shape[0]), -3.0, 3.0)
            out[name] = tuple((v * (1.0 + rel_std * z)).tolist())
        return replace(self, **out)


# --------------------------------------------------------------------------
# Faults
# --------------------------------------------------------------------------
@dataclass(frozen=True)
class Fault:
    """A physical fault, active from sample ``onset_step`` on.

    kind: FAULT_* number or name.  ``magnitude`` / ``location`` None -> default:
      WEIGHT        magnitude = mass in kg (0.050); location = sphere 1..6 whose
                    lower end carries it (6 = tip).
      ELASTIC_BAND  magnitude = band stiffness in N/m (15); location = sphere
                    1..6 the band is looped around (4).  ``anchor`` (x, y, z)
                    in m defaults to the sphere's straight-pose centre +
                    BAND_ANCHOR_OFFSET; ``rest_length`` defaults to
                    BAND_REST_LENGTH.  The band pulls only (tension >= 0).
      CABLE_TIE     magnitude = fraction 0..1 of the string pull captured by
                    the tie (1.0: strings fully bound); location = sphere 1..6
                    (3).  The string below the tie keeps its length at onset.
      MOTOR_SHUTDOWN magnitude = fraction 0..1 of the string tension lost
                    (1.0: unpowered, neither pulls nor holds); location =
                    motor 1..4 (3).
    """

    kind: int
    onset_step: int = 0
    magnitude: float | None = None
    location: int | None = None
    anchor: tuple | None = None
    rest_length: float | None = None

    def __post_init__(self):
        kind = parse_fault_kind(self.kind)
        object.__setattr__(self, "kind", kind)
        o = self.onset_step
        if isinstance(o, bool) or not isinstance(o, (int, np.integer)) or o < 0:
            raise ValueError(f"onset_step must be an integer >= 0, got {o!r}")
        object.__setattr__(self, "onset_step", int(o))
        if kind == FAULT_NONE:
            return
        mag = DEFAULT_MAGNITUDE[kind] if self.magnitude is None else self.magnitude
        try:
            mag = float(mag)
        except (TypeError, ValueError):
            raise ValueError(f"fault magnitude must be a number, got {self.magnitude!r}") from None
        if not math.isfinite(mag) or mag < 0:
            raise ValueError(f"fault magnitude must be finite and >= 0, got {self.magnitude!r}")
        if kind in (FAULT_CABLE_TIE, FAULT_MOTOR_SHUTDOWN) and mag > 1.0:
            raise ValueError(f"{FAULT_NAMES[kind]} magnitude is a fraction in [0, 1], got {mag}")
        if mag > MAX_MAGNITUDE[kind]:
            unit = {FAULT_WEIGHT: " kg", FAULT_ELASTIC_BAND: " N/m"}.get(kind, "")
            raise ValueError(f"{FAULT_NAMES[kind]} magnitude {mag:g}{unit} is outside the "
                             f"physical range [0, {MAX_MAGNITUDE[kind]:g}]{unit}")
        object.__setattr__(self, "magnitude", mag)
        loc = DEFAULT_LOCATION[kind] if self.location is None else self.location
        hi = 4 if kind == FAULT_MOTOR_SHUTDOWN else N_SEGMENTS
        if isinstance(loc, bool) or not isinstance(loc, (int, np.integer)) or not 1 <= loc <= hi:
            what = "motor number" if hi == 4 else "sphere index"
            raise ValueError(f"{FAULT_NAMES[kind]} location must be a {what} 1..{hi}, got {loc!r}")
        object.__setattr__(self, "location", int(loc))
        if self.anchor is not None:
            a = tuple(float(x) for x in self.anchor)
            if len(a) != 3 or not all(math.isfinite(x) for x in a):
                raise ValueError(f"band anchor must be 3 finite numbers, got {self.anchor!r}")
            object.__setattr__(self, "anchor", a)
        if self.rest_length is not None:
            rl = float(self.rest_length)
            if not math.isfinite(rl) or rl < 0:
                raise ValueError(f"band rest_length must be finite and >= 0, "
                                 f"got {self.rest_length!r}")
            object.__setattr__(self, "rest_length", rl)

    @property
    def name(self) -> str:
        return FAULT_NAMES.get(self.kind, "none")


def validate_fault(fault) -> "Fault | None":
    """Check a Fault (or None); returns it, raises ValueError if invalid.

    Fault validates itself on construction; this also rejects other types.
    """
    if fault is None:
        return None
    if not isinstance(fault, Fault):
        raise ValueError(f"expected a Fault, got {fault!r}")
    Fault(fault.kind, fault.onset_step, fault.magnitude, fault.location,
          fault.anchor, fault.rest_length)  # the constructor's checks, again
    return fault


def describe_fault(fault: "Fault | None") -> str:
    """One-line human description with the effective (defaulted) values."""
    if fault is None or fault.kind == FAULT_NONE:
        return "none"
    k, m, loc, on = fault.kind, fault.magnitude, fault.location, fault.onset_step
    if k == FAULT_WEIGHT:
        where = "the tip" if loc == N_SEGMENTS else f"the lower end of sphere {loc}"
        text = f"weight: {m * 1e3:.0f} g hung from {where}"
    elif k == FAULT_ELASTIC_BAND:
        anchor = fault.anchor
        a = "default anchor 90 mm beside it on +x" if anchor is None else \
            "anchor ({:.3f}, {:.3f}, {:.3f}) m".format(*anchor)
        rest = BAND_REST_LENGTH if fault.rest_length is None else fault.rest_length
        text = f"band: {m:g} N/m around sphere {loc}, {a}, rest length {rest * 1e3:.0f} mm"
    elif k == FAULT_CABLE_TIE:
        text = f"tie: strings bound to sphere {loc} (grip {m:g})"
    else:
        text = f"motor: motor {loc} shut down (tension lost {m:g})"
    return f"{text}, from step {on}"


# --------------------------------------------------------------------------
# Simulator
# --------------------------------------------------------------------------
def _tridiag(k):
    """Stiffness-like matrix of chained joints: energy 0.5*sum k_i (q_i - q_{i-1})^2."""
    n = len(k)
    mat = np.zeros((n, n))
    for i in range(n):
        mat[i, i] += k[i]
        if i > 0:
            mat[i - 1, i - 1] += k[i]
            mat[i, i - 1] -= k[i]
            mat[i - 1, i] -= k[i]
    return mat


def _block2(a, b):
    out = np.zeros((2 * N_SEGMENTS, 2 * N_SEGMENTS))
    out[:N_SEGMENTS, :N_SEGMENTS] = a
    out[N_SEGMENTS:, N_SEGMENTS:] = b
    return out


def _check_seed(seed):
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
    return int(seed)


class TrunkSimulator:
    """Tendon-driven soft trunk, stepped one sample period at a time.

    ``measure()`` gives the noisy tracked tip at the current time ``step*ts``;
    ``advance(u1, u2)`` applies the commanded steps over one period.  The
    noise of sample k is fixed by the seed (calling ``measure`` twice at the
    same step returns the same value), so a faulty run and the healthy run of
    the same seed see the same noise.
    """

    def __init__(self, seed: int = 0, params: TrunkParams | None = None,
                 noise_std: float = 2e-4, ts: float = 0.12,
                 amplitude: int = PEAK_STEPS, param_spread: float = 0.02,
                 substeps: int | None = None, samples_per_move: int = SAMPLES_PER_MOVE,
                 start: tuple[float, float] | None = None):
        seed = _check_seed(seed)
        for name, v in (("noise_std", noise_std), ("ts", ts), ("param_spread", param_spread)):
            if not (isinstance(v, (int, float, np.floating, np.integer))
                    and math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
        if ts <= 0:
            raise ValueError(f"ts must be > 0, got {ts!r}")
        if substeps is None:  # internal step <= 15 ms (8 substeps at ts = 0.12 s)
            substeps = max(1, math.ceil(ts / MAX_SUBSTEP - 1e-9))
        if isinstance(substeps, bool) or not isinstance(substeps, (int, np.integer)) \
                or substeps < 1:
            raise ValueError(f"substeps must be an integer >= 1, got {substeps!r}")
        if params is not None and not isinstance(params, TrunkParams):
            raise ValueError("params must be a TrunkParams or None")
        self.seed = seed
        self.ts = float(ts)
        self.noise_std = float(noise_std)
        self.substeps = int(substeps)
        self._h = self.ts / self.substeps
        ss = np.random.SeedSequence(seed)
        p_seq, n_seq = ss.spawn(2)
        base = params if params is not None else TrunkParams()
        self.nominal_params = base
        self.params = base.varied(np.random.default_rng(p_seq), param_spread) \
            if param_spread > 0 else base
        # measurement noise: one stream of standard normals (3 per sample) drawn in chunks
        # of NOISE_CHUNK samples; only the current chunk is kept (memory flat however long
        # the run).  Generator.standard_normal fills row by row, so chunked draws give
        # the same numbers as one long draw (the dataset bags stay bit-for-bit identical).
        self._noise_seq = n_seq
        self._noise_rng = np.random.default_rng(n_seq)
        self._noise = np.zeros((0, 3))
        self._noise_base = 0                    # sample index of self._noise[0]

        if start is None:
            start = start_positions(amplitude, samples_per_move)
        p1, p2 = (float(start[0]), float(start[1]))
        if not (math.isfinite(p1) and math.isfinite(p2)):
            raise ValueError(f"start positions must be finite, got {start!r}")
        #: motor positions in steps (string reeled in), motors 1..4
        self._motor = [p1, p2, -p1, -p2]
        self.step = 0
        self._fault: Fault | None = None       # scheduled / active fault
        self._active = False
        self._y = np.zeros(4 * N_SEGMENTS)      # [phi_x, phi_y, om_x, om_y]
        self._phi = self._y[:2 * N_SEGMENTS].reshape(2, N_SEGMENTS)
        self._om = self._y[2 * N_SEGMENTS:].reshape(2, N_SEGMENTS)
        self._setup_robot()
        self._configure(None)
        self._settle()

    # ---------------------------------------------------------------- setup
    def _setup_robot(self):
        p = self.params
        n = N_SEGMENTS
        self._L = np.array(p.seg_length)
        self._c = p.com_fraction * self._L
        self._m = np.array(p.seg_mass)
        h = p.sphere_flatness * self._L
        R = np.array(p.sphere_radius)
        inertia = self._m * (R ** 2 + (h / 2.0) ** 2) / 5.0  # oblate ellipsoid, transverse
        M = np.diag(inertia)
        for i in range(n):
            J = np.zeros(n)
            J[:i] = self._L[:i]
            J[i] = self._c[i]
            M += self._m[i] * np.outer(J, J)
        self._M0 = M
        self._Kj = _tridiag(p.joint_stiffness)
        self._Cj = _tridiag(p.joint_damping)
        below = np.array([self._m[i + 1:].sum() for i in range(n)])
        self._W0 = self._m * self._c + self._L * below   # gravity lever-mass, kg m
        self._rj = np.array(p.string_radius)
        self._w_full = self._w_for(n)
        self._ks = list(p.string_stiffness)
        self._s0 = [t / k if k > 0 else 0.0 for t, k in zip(p.pretension, p.string_stiffness)]
        self._gain = list(p.step_length)
        self._g = p.gravity

    def _w_for(self, attach):
        """String moment-arm weights w (generalised force = w * net pull)."""
        r = np.zeros(N_SEGMENTS + 1)
        r[:attach] = self._rj[:attach]
        return r[:-1] - r[1:]

    def _lever(self, loc, point="centre"):
        """Lever of each segment to the centre (or lower end) of sphere loc."""
        lev = np.zeros(N_SEGMENTS)
        lev[:loc - 1] = self._L[:loc - 1]
        lev[loc - 1] = self._c[loc - 1] if point == "centre" else self._L[loc - 1]
        return lev

    def _configure(self, fault: Fault | None):
        """(Re)build the model arrays for the given active fault (or none)."""
        M = self._M0.copy()
        W = self._W0.copy()
        w = self._w_full.copy()
        self._tie_offset = (0.0, 0.0)
        self._scale = [1.0, 1.0, 1.0, 1.0]
        self._band = None
        kind = fault.kind if fault is not None else FAULT_NONE
        if kind == FAULT_WEIGHT:
            lev = self._lever(fault.location, point="end")
            M = M + fault.magnitude * np.outer(lev, lev)
            W = W + fault.magnitude * lev
        elif kind == FAULT_CABLE_TIE:
            mu = fault.magnitude
            w = mu * self._w_for(fault.location) + (1.0 - mu) * self._w_full
            # the string below the tie keeps its onset length: tension continuous
            d = self._phi @ (w - self._w_full)
            self._tie_offset = (float(d[0]), float(d[1]))
        elif kind == FAULT_MOTOR_SHUTDOWN:
            self._scale[fault.location - 1] = 1.0 - fault.magnitude
        elif kind == FAULT_ELASTIC_BAND:
            loc = fault.location
            lev = self._lever(loc)
            if fault.anchor is not None:
                anchor = np.array(fault.anchor)
            else:
                anchor = np.array([0.0, 0.0, float(lev.sum())]) + np.array(BAND_ANCHOR_OFFSET)
            rest = BAND_REST_LENGTH if fault.rest_length is None else fault.rest_length
            self._band = (float(fault.magnitude), anchor, rest, lev)
        self._Mcur = M
        self._Wg = self._g * W
        self._w = w
        self._cache = {}

    def _matrices(self, key):
        """Linearly implicit trapezoid update matrices for an active set."""
        mats = self._cache.get(key)
        if mats is not None:
            return mats
        h = self._h
        act = key[:4]
        kap = [0.0, 0.0]  # plane x: strings 2, 4; plane y: strings 1, 3
        for k in range(4):
            if act[k]:
                kap[1 if k in (0, 2) else 0] += self._ks[k] * self._scale[k]
        M, Kj, C = self._Mcur, self._Kj, self._Cj
        blocks = []
        for plane in (0, 1):
            K = Kj + np.diag(self._Wg) + kap[plane] * np.outer(self._w, self._w)
            if key[4]:
                kb, _, _, lev = self._band
                K = K + kb * np.outer(lev, lev)
            S_inv = np.linalg.inv(M + 0.5 * h * C + 0.25 * h * h * K)
            A = h * S_inv
            P = -A @ Kj
            R = -A @ C - 0.5 * h * h * S_inv @ K
            blocks.append((A, P, R, K))
        A = _block2(blocks[0][0], blocks[1][0])
        PR = np.hstack([_block2(blocks[0][1], blocks[1][1]),
                        _block2(blocks[0][2], blocks[1][2])])
        Kst = _block2(blocks[0][3], blocks[1][3])
        mats = (A, PR, Kst)
        self._cache[key] = mats
        return mats

    # ---------------------------------------------------------------- forces
    def _forces(self, motor):
        """Non-linear generalised forces (gravity, strings, band) -> (Q, key, T).

        Q has shape (2, 6) (x-plane, y-plane); the joint elasticity and
        damping are linear and handled by the update matrices.
        """
        phi = self._phi
        r = np.hypot(phi[0], phi[1]) + 1e-300
        sig = np.sin(r) / r
        Q = phi * (-self._Wg * sig)
        bx, by = (phi @ self._w).tolist()
        bx -= self._tie_offset[0]
        by -= self._tie_offset[1]
        s0, gain, ks, sc = self._s0, self._gain, self._ks, self._scale
        s1 = s0[0] + gain[0] * motor[0] - by
        s2 = s0[1] + gain[1] * motor[1] - bx
        s3 = s0[2] + gain[2] * motor[2] + by
        s4 = s0[3] + gain[3] * motor[3] + bx
        a1, a2, a3, a4 = s1 > 0.0, s2 > 0.0, s3 > 0.0, s4 > 0.0
        t1 = ks[0] * s1 * sc[0] if a1 else 0.0
        t2 = ks[1] * s2 * sc[1] if a2 else 0.0
        t3 = ks[2] * s3 * sc[2] if a3 else 0.0
        t4 = ks[3] * s4 * sc[3] if a4 else 0.0
        Q += np.outer((t2 - t4, t1 - t3), self._w)
        band_on = False
        if self._band is not None:
            kb, anchor, rest, lev = self._band
            cr = np.cos(r)
            ph_h = phi * sig
            P = np.array([ph_h[0] @ lev, ph_h[1] @ lev, cr @ lev])
            vec = anchor - P
            dist = math.sqrt(float(vec @ vec))
            if dist > rest and kb > 0:
                band_on = True
                F = (kb * (dist - rest) / dist) * vec
                fh = F[:2]
                # d(sigma)/dr / r = (cos r - sigma) / r^2, series for small r
                r2 = r * r
                q = np.where(r > 1e-3, (cr - sig) / np.where(r > 1e-3, r2, 1.0),
                             -1.0 / 3.0 + r2 / 30.0)
                pdotf = fh @ phi
                gen = sig * fh[:, None] + (q * pdotf) * phi - (sig * F[2]) * phi
                Q += gen * lev
        key = (a1, a2, a3, a4, band_on)
        return Q, key, (t1, t2, t3, t4)

    # ---------------------------------------------------------------- settle
    def _settle(self, tol=1e-13, max_iter=200):
        """Static equilibrium at the current motor positions (zero velocity)."""
        self._om[:] = 0.0
        for _ in range(max_iter):
            Q, key, _ = self._forces(self._motor)
            resid = Q.ravel() - (_block2(self._Kj, self._Kj) @ self._y[:12])
            K = self._matrices(key)[2]
            dphi = np.linalg.solve(K, resid)
            self._y[:12] += dphi
            if float(np.max(np.abs(dphi))) < tol:
                break
        self._om[:] = 0.0

    # ---------------------------------------------------------------- public
    def set_fault(self, fault: Fault | None) -> None:
        """Schedule ``fault`` (active from sample ``fault.onset_step`` on; if
        that step has already passed it becomes active at the next
        ``advance``).  ``None`` (or kind 0) removes any fault immediately."""
        if fault is not None and not isinstance(fault, Fault):
            raise ValueError(f"set_fault expects a Fault or None, got {fault!r}")
        if fault is None or fault.kind == FAULT_NONE:
            self._fault = None
            if self._active:
                self._active = False
                self._configure(None)
            return
        self._fault = fault
        self._active = False
        self._configure(None)

    @property
    def fault(self) -> Fault | None:
        """The scheduled or active fault (None if healthy)."""
        return self._fault

    @property
    def active_fault(self) -> int:
        """Kind of the fault acting on the dynamics during the period that
        starts at the current step (0 if none)."""
        f = self._fault
        if f is None:
            return FAULT_NONE
        return f.kind if (self._active or self.step >= f.onset_step) else FAULT_NONE

    @property
    def time(self) -> float:
        return self.step * self.ts

    @property
    def motor_positions(self) -> np.ndarray:
        """Motor positions (steps reeled in) of motors 1..4."""
        return np.array(self._motor)

    @property
    def pair_positions(self) -> np.ndarray:
        """(p1, p2) = (motor 1, motor 2) positions in steps."""
        return np.array(self._motor[:2])

    @property
    def tensions(self) -> np.ndarray:
        """Current string tensions (N) of strings 1..4 (always >= 0)."""
        return np.array(self._forces(self._motor)[2])

    @property
    def joint_angles(self) -> np.ndarray:
        """Absolute tilt vectors of the segments, shape (6, 2) [x, y], rad."""
        return self._phi.T.copy()

    def sphere_centres(self) -> np.ndarray:
        """Noise-free sphere centre positions, shape (6, 3), m."""
        phi = self._phi
        r = np.hypot(phi[0], phi[1]) + 1e-300
        sig = np.sin(r) / r
        d = np.stack([phi[0] * sig, phi[1] * sig, np.cos(r)], axis=1)  # (6, 3)
        ends = np.vstack([np.zeros(3), np.cumsum(d * self._L[:, None], axis=0)])
        return ends[:-1] + d * self._c[:, None]

    @property
    def true_tip(self) -> np.ndarray:
        """Noise-free tip position (x, y, z), m."""
        phi = self._phi
        r = np.hypot(phi[0], phi[1]) + 1e-300
        sig = np.sin(r) / r
        L = self._L
        return np.array([(phi[0] * sig) @ L, (phi[1] * sig) @ L, np.cos(r) @ L])

    def _noise_at(self, k):
        """Standard-normal noise (3,) of sample k (see __init__; a step back before the
        kept chunk re-draws the stream from the seed)."""
        k = int(k)
        if k < self._noise_base:
            self._noise_rng = np.random.default_rng(self._noise_seq)
            self._noise, self._noise_base = np.zeros((0, 3)), 0
        end = self._noise_base + self._noise.shape[0]
        while k >= end:
            # skip whole chunks that are not needed (drawn, so the stream stays in step)
            self._noise_base = end
            self._noise = self._noise_rng.standard_normal((NOISE_CHUNK, 3))
            end = self._noise_base + NOISE_CHUNK
        return self._noise[k - self._noise_base]

    def measure(self) -> np.ndarray:
        """Tracked tip (x, y, z) in m at the current step, with Gaussian noise."""
        return self.true_tip + self.noise_std * self._noise_at(self.step)

    def advance(self, u1: float, u2: float) -> None:
        """Apply ``u1``/``u2`` motor steps over one sample period ``ts``.

        Motor 1 reels in ``u1`` steps and motor 3 pays out ``u1``; motor 2
        reels in ``u2`` and motor 4 pays out ``u2``.  The steps are spread
        uniformly over the period (constant step rate).
        """
        try:
            u1 = float(u1)
            u2 = float(u2)
        except (TypeError, ValueError):
            raise ValueError(f"u1, u2 must be numbers, got {u1!r}, {u2!r}") from None
        if not (math.isfinite(u1) and math.isfinite(u2)):
            raise ValueError(f"u1, u2 must be finite, got {u1!r}, {u2!r}")
        f = self._fault
        if f is not None and not self._active and self.step >= f.onset_step:
            self._configure(f)
            self._active = True
        m0 = self._motor
        du = (u1, u2, -u1, -u2)
        n = self.substeps
        h = self._h
        half_h = 0.5 * h
        y = self._y
        phi_flat = y[:12]
        om_flat = y[12:]
        mats = self._matrices
        forces = self._forces
        for i in range(n):
            frac = (i + 0.5) / n
            motor = (m0[0] + du[0] * frac, m0[1] + du[1] * frac,
                     m0[2] + du[2] * frac, m0[3] + du[3] * frac)
            Q, key, _ = forces(motor)
            A, PR, _ = mats(key)
            dom = A @ Q.ravel() + PR @ y
            phi_flat += h * om_flat + half_h * dom
            om_flat += dom
        self._motor = [m0[k] + du[k] for k in range(4)]
        self.step += 1


# --------------------------------------------------------------------------
# Whole runs
# --------------------------------------------------------------------------
@dataclass
class SimRun:
    """One simulated run; row k = sample k (time k*ts).

    u[k] is commanded over [k*ts, (k+1)*ts); tip[k] is measured at k*ts before
    u[k] acts; fault[k] is the kind active during the period starting at k.
    """

    step: np.ndarray      # (n,) uint32
    stamp: np.ndarray     # (n,) float64 s
    u: np.ndarray         # (n, 2) float64 steps [u1, u2]
    tip: np.ndarray       # (n, 3) float64 m, measured (noisy)
    fault: np.ndarray     # (n,) uint8
    true_tip: np.ndarray | None = None  # (n, 3) noise-free tip
    tension: np.ndarray | None = None   # (n, 4) string tensions at k*ts, N
    seed: int = 0
    ts: float = 0.12

    def __len__(self):
        return int(self.step.shape[0])


def simulate_run(seed: int = 0, loops: int = 6, fault: Fault | None = None,
                 ts: float = 0.12, noise_std: float = 2e-4,
                 amplitude: int = PEAK_STEPS, params: TrunkParams | None = None,
                 param_spread: float = 0.02, substeps: int | None = None,
                 u: np.ndarray | None = None) -> SimRun:
    """Simulate ``loops`` reference loops (or the given ``u``, shape (n, 2)).

    The fault (if any) acts from the period starting at sample
    ``fault.onset_step``, so ``tip[onset + 1]`` is the first sample that can
    differ from the healthy run of the same seed.
    """
    if u is None:
        u = reference_inputs(loops, amplitude)
    u = np.asarray(u, dtype=np.float64)
    if u.ndim != 2 or u.shape[1] != 2:
        raise ValueError(f"u must have shape (n, 2), got {u.shape}")
    if not np.all(np.isfinite(u)):
        raise ValueError("u contains NaN or infinite values")
    sim = TrunkSimulator(seed=seed, params=params, noise_std=noise_std, ts=ts,
                         amplitude=amplitude, param_spread=param_spread,
                         substeps=substeps)
    if fault is not None:
        sim.set_fault(fault)
    n = u.shape[0]
    tip = np.empty((n, 3))
    true_tip = np.empty((n, 3))
    tension = np.empty((n, 4))
    fk = np.zeros(n, dtype=np.uint8)
    for k in range(n):
        fk[k] = sim.active_fault
        true_tip[k] = sim.true_tip
        tip[k] = true_tip[k] + sim.noise_std * sim._noise_at(k)
        tension[k] = sim.tensions
        sim.advance(u[k, 0], u[k, 1])
    return SimRun(step=np.arange(n, dtype=np.uint32), stamp=np.arange(n) * float(ts),
                  u=u.copy(), tip=tip, fault=fk, true_tip=true_tip,
                  tension=tension, seed=int(seed), ts=float(ts))


if __name__ == "__main__":  # tiny timing / sanity print
    import time
    t0 = time.perf_counter()
    run = simulate_run(seed=0, loops=6)
    dt = time.perf_counter() - t0
    pp = (run.true_tip.max(0) - run.true_tip.min(0)) * 1e3
    print(f"720 samples in {dt:.3f} s; p-p x {pp[0]:.1f} mm, y {pp[1]:.1f} mm, z {pp[2]:.1f} mm")
