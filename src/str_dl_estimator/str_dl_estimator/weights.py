"""Averaged-weights file (.npz, the layout of np.savez_compressed at zlib level 1, read
with allow_pickle=False).

Keys (format_version 1; n = state dim, K = nodes that learned):

    format_version      int64 ()        FORMAT_VERSION
    state_names         <U (n,)         ('u1', 'u2', 'x', 'y', 'z')
    lattice_lower       float64 (n,)    first centre per dimension
    lattice_upper       float64 (n,)    last centre per dimension
    lattice_m           int64 ()        centres per dimension (N = m**n)
    lattice_widths      float64 (n,)    eta_d
    lattice_truncation  float64 ()      local-box cut-off in widths
    a, alpha, ts        float64 ()      Eqs. 3-4 parameters, sample period [s]
    P                   float64 (n, n)  Eq. 4 gain
    B                   float64 (n, n)  default Eq. 6 gain
    wbar_indices        int64 (K,)      flat node indices (C-order), unique, in [0, N)
    wbar_values         float64 (K, n)  Wbar at those nodes (all others are 0)
    wbar_excitation     float64 (K,)    max activation of the node during training
    domain_iota         float64 ()      trained node <=> excitation >= iota
    domain_reference    float64 ()      median trained-node activation mass on the training data
    prov_bag_paths      <U (n_bags,)    training bags
    prov_bag_sha256     <U (n_bags,)    their SHA-256 (directory: see sha256_path)
    prov_window         int64 (2,)      Eq. 5 range (ka, kb), 0-based inclusive
                                        (the paper's 1-based samples ka+1 .. kb+1)
    prov_created_utc    <U ()           ISO-8601 creation time
    prov_n_samples      int64 ()        training samples
    prov_n_trained      int64 ()        K
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import math
import os
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .lattice import Lattice

FORMAT_VERSION = 1
SUPPORTED_VERSIONS = (1,)
STATE_NAMES = ("u1", "u2", "x", "y", "z")
DEFAULT_B = 0.5


class WeightsError(ValueError):
    """The weights file is unreadable or inconsistent (message names the file)."""


# ---------------------------------------------------------------- stated bounds
# Checked from the file's small scalars BEFORE anything of lattice size is allocated.
MAX_STATE_DIM = 8                    # n (the STR state is 5-D)
MAX_LATTICE_M = 40                   # centres per dimension (default 12)
MAX_TRUNCATION = 6.0                 # local box cut-off in widths (default 2.5)
MAX_LOCAL_NODES = 20_000             # nodes in the per-sample box (default 5^5 = 3125)
MAX_WIDTH_RATIO = 100.0              # eta_d / spacing_d (default 1)
MEMORY_LIMIT_BYTES = 1 << 30         # 1 GiB: estimated lattice-sized arrays of a user
MAX_FILE_BYTES = 256 << 20           # 256 MiB: uncompressed size of all npz members


def lattice_memory_bytes(m: int, n: int) -> int:
    """Estimated peak bytes of the lattice-sized arrays a user of weights allocates:
    the estimator's dense lookup (N, n + 1) plus a dense Wbar (N, n), float64, N = m^n."""
    N = int(m) ** int(n)
    return N * (2 * int(n) + 1) * 8


def check_lattice_size(m: int, n: int, truncation: float | None = None,
                       n_local: int | None = None) -> None:
    """ValueError (one line) when a lattice of m^n nodes, this truncation or this local box
    exceeds the stated bounds (MAX_*, MEMORY_LIMIT_BYTES). Pure arithmetic, no allocation."""
    if not 1 <= n <= MAX_STATE_DIM:
        raise ValueError(f"state dimension n={n} outside 1..{MAX_STATE_DIM}")
    if not 2 <= m <= MAX_LATTICE_M:
        raise ValueError(f"lattice_m={m} outside 2..{MAX_LATTICE_M}")
    mem = lattice_memory_bytes(m, n)
    if mem > MEMORY_LIMIT_BYTES:
        raise ValueError(f"lattice of {m}^{n} = {m ** n} nodes needs about {mem / 2**30:.2f} "
                         f"GiB (limit {MEMORY_LIMIT_BYTES / 2**30:g} GiB)")
    if truncation is not None and not 0 < truncation <= MAX_TRUNCATION:
        raise ValueError(f"lattice_truncation={truncation} outside (0, {MAX_TRUNCATION:g}] "
                         f"widths")
    if n_local is not None and n_local > MAX_LOCAL_NODES:
        raise ValueError(f"local box of {n_local} nodes per sample (limit {MAX_LOCAL_NODES}; "
                         f"truncation or widths too large for the spacing)")


def as_gain_matrix(B, n: int, name: str = "B") -> np.ndarray:
    """Scalar -> b I, (n,) -> diag, (n, n) as is; finite float64 (n, n)."""
    B = np.asarray(B, dtype=np.float64)
    if B.ndim == 0:
        B = float(B) * np.eye(n)
    elif B.shape == (n,):
        B = np.diag(B)
    if B.shape != (n, n):
        raise ValueError(f"{name} must be scalar, ({n},) or ({n}, {n}), got shape {B.shape}")
    if not np.all(np.isfinite(B)):
        raise ValueError(f"{name} must be finite")
    return B


def parse_gain(text: str, name: str = "gain"):
    """Command-line gain text: '0.5' -> 0.5 (b I); '1,2,3,4,5' (or spaces) -> (n,) diag.
    ValueError naming `name` when it is not finite number(s); see as_gain_matrix."""
    parts = [t for t in str(text).replace(",", " ").split() if t]
    try:
        vals = [float(t) for t in parts]
    except ValueError:
        raise ValueError(f"{name}: expected a number or comma-separated numbers, "
                         f"got {text!r}") from None
    if not vals or not all(np.isfinite(v) for v in vals):
        raise ValueError(f"{name}: expected finite number(s), got {text!r}")
    return vals[0] if len(vals) == 1 else np.asarray(vals)


@dataclass
class Provenance:
    bag_paths: tuple = ()
    bag_sha256: tuple = ()
    window: tuple = (0, 0)          # (ka, kb) 0-based inclusive
    created_utc: str = ""
    n_samples: int = 0
    n_trained: int = 0


@dataclass
class DLWeights:
    """Everything the estimator needs (see module docstring for meanings)."""

    lattice: Lattice
    a: float
    alpha: float
    P: np.ndarray
    B: np.ndarray
    ts: float
    indices: np.ndarray             # (K,) int64
    values: np.ndarray              # (K, n) float64
    excitation: np.ndarray          # (K,) float64
    domain_iota: float
    domain_reference: float
    state_names: tuple = STATE_NAMES
    provenance: Provenance = field(default_factory=Provenance)

    @property
    def n(self) -> int:
        return self.lattice.n

    def dense(self) -> np.ndarray:
        """(N, n) dense Wbar."""
        W = np.zeros((self.lattice.N, self.n))
        W[self.indices] = self.values
        return W


def sha256_path(path) -> str:
    """SHA-256 hex of a file; for a directory (a ROS 2 bag folder) the SHA-256 of
    the sorted lines '<relative path> <file sha256>' of all files below it."""
    p = Path(path)
    if p.is_dir():
        lines = []
        for f in sorted(q for q in p.rglob("*") if q.is_file()):
            lines.append(f"{f.relative_to(p).as_posix()} {sha256_path(f)}\n")
        return hashlib.sha256("".join(lines).encode()).hexdigest()
    h = hashlib.sha256()
    with open(p, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def weights_from_result(result, bag_paths=(), B=DEFAULT_B, state_names=None,
                        created_utc: str | None = None) -> DLWeights:
    """DLWeights from a learning.TrainResult; hashes the bag files/folders.
    state_names None -> STATE_NAMES for n = 5, else 's0', 's1', ..."""
    n = result.lattice.n
    if state_names is None:
        state_names = STATE_NAMES if n == len(STATE_NAMES) else tuple(f"s{d}" for d in range(n))
    if len(state_names) != n:
        raise ValueError(f"need {n} state names, got {len(state_names)}")
    paths = tuple(str(p) for p in bag_paths)
    if created_utc is None:
        created_utc = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
    prov = Provenance(paths, tuple(sha256_path(p) for p in paths), tuple(result.window),
                      created_utc, result.n_samples, int(result.indices.size))
    return DLWeights(result.lattice, result.a, result.alpha, np.array(result.P),
                     as_gain_matrix(B, n), result.ts, result.indices, result.values,
                     result.excitation, result.domain_iota, result.domain_reference,
                     tuple(state_names), prov)


def _file_arrays(w: DLWeights) -> dict:
    """The .npz keys and arrays of w (module docstring); ``prov_*`` are provenance."""
    lat, p = w.lattice, w.provenance
    return dict(
        format_version=np.int64(FORMAT_VERSION),
        state_names=np.array(w.state_names, dtype=str),
        lattice_lower=lat.lower, lattice_upper=lat.upper, lattice_m=np.int64(lat.m),
        lattice_widths=lat.widths, lattice_truncation=np.float64(lat.truncation),
        a=np.float64(w.a), alpha=np.float64(w.alpha), ts=np.float64(w.ts),
        P=np.asarray(w.P, np.float64), B=np.asarray(w.B, np.float64),
        wbar_indices=np.asarray(w.indices, np.int64),
        wbar_values=np.asarray(w.values, np.float64),
        wbar_excitation=np.asarray(w.excitation, np.float64),
        domain_iota=np.float64(w.domain_iota), domain_reference=np.float64(w.domain_reference),
        prov_bag_paths=np.array(p.bag_paths, dtype=str).reshape(-1),
        prov_bag_sha256=np.array(p.bag_sha256, dtype=str).reshape(-1),
        prov_window=np.asarray(p.window, np.int64),
        prov_created_utc=np.array(p.created_utc, dtype=str),
        prov_n_samples=np.int64(p.n_samples), prov_n_trained=np.int64(p.n_trained),
    )


def model_sha256(w: DLWeights) -> str:
    """SHA-256 of what the estimator computes with: every file key but the ``prov_*`` ones.

    Provenance (bag paths, creation time) is left out, so a deterministic retraining on
    the same bags gives the same digest although the file's bytes differ.
    """
    return digest(_file_arrays(w))


def digest(arrays: dict) -> str:
    """SHA-256 of a model file's arrays (any kind of model), the ``prov_*`` keys left out."""
    h = hashlib.sha256()
    for key, a in arrays.items():
        if key.startswith("prov_"):
            continue
        a = np.ascontiguousarray(a)
        h.update(f"{key}:{a.dtype.str}{a.shape};".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def save_weights(path, w: DLWeights, compressed: bool = True) -> None:
    """Write w to path (.npz).  np.savez appends '.npz' if missing; pass the full name.

    compressed: the layout of np.savez_compressed (a zip of .npy members, deflated)
    at zlib level 1, except ``wbar_values`` (float64 weights, ~5 % smaller deflated),
    which is stored: deflating it is most of the cost of writing for little gain.  Read
    by np.load / load_weights like any npz (CRC-checked either way)."""
    arrays = _file_arrays(w)
    if not compressed:
        np.savez(path, **arrays)
        return
    if isinstance(path, (str, os.PathLike)) and not os.fspath(path).endswith(".npz"):
        path = os.fspath(path) + ".npz"
    with zipfile.ZipFile(path, mode="w", compression=zipfile.ZIP_DEFLATED,
                         compresslevel=1, allowZip64=True) as zf:
        for key, val in arrays.items():
            member = key + ".npy"                        # deflated, level 1
            if key == "wbar_values":
                member = zipfile.ZipInfo(member, date_time=_dt.datetime.now().timetuple()[:6])
                member.compress_type = zipfile.ZIP_STORED
            with zf.open(member, "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.asanyarray(val), allow_pickle=False)


# key -> (dtype kind(s), expected shape as a function of (n, K, n_bags) or None)
_SCHEMA = {
    "format_version": ("iu", lambda n, K, b: ()),
    "state_names": ("U", lambda n, K, b: (n,)),
    "lattice_lower": ("f", lambda n, K, b: (n,)),
    "lattice_upper": ("f", lambda n, K, b: (n,)),
    "lattice_m": ("iu", lambda n, K, b: ()),
    "lattice_widths": ("f", lambda n, K, b: (n,)),
    "lattice_truncation": ("f", lambda n, K, b: ()),
    "a": ("f", lambda n, K, b: ()),
    "alpha": ("f", lambda n, K, b: ()),
    "ts": ("f", lambda n, K, b: ()),
    "P": ("f", lambda n, K, b: (n, n)),
    "B": ("f", lambda n, K, b: (n, n)),
    "wbar_indices": ("iu", lambda n, K, b: (K,)),
    "wbar_values": ("f", lambda n, K, b: (K, n)),
    "wbar_excitation": ("f", lambda n, K, b: (K,)),
    "domain_iota": ("f", lambda n, K, b: ()),
    "domain_reference": ("f", lambda n, K, b: ()),
    "prov_bag_paths": ("U", lambda n, K, b: (b,)),
    "prov_bag_sha256": ("U", lambda n, K, b: (b,)),
    "prov_window": ("iu", lambda n, K, b: (2,)),
    "prov_created_utc": ("U", lambda n, K, b: ()),
    "prov_n_samples": ("iu", lambda n, K, b: ()),
    "prov_n_trained": ("iu", lambda n, K, b: ()),
}


def load_weights(path) -> DLWeights:
    """Read and validate a weights file; any problem -> WeightsError naming the file."""
    path = os.fspath(path)

    def fail(msg):
        raise WeightsError(f"weights file {path!r}: {msg}")

    try:
        with open(path, "rb") as fh:
            magic = fh.read(4)
    except OSError as exc:
        fail(f"cannot open ({exc.strerror or exc})")
    if magic[:2] != b"PK":
        fail("not an .npz archive (no zip signature)")
    data = {}
    try:
        # the zip directory first: unknown keys and sizes are refused before any member
        # is read (np.load of an npz is lazy)
        with zipfile.ZipFile(path) as zf:
            infos = zf.infolist()
        names = [i.filename for i in infos]
        if "model_kind.npy" in names:
            fail("an ARX residual model or an OE model (train --model arx|oe), not DL "
                 "averaged weights; "
                 "this tool needs DL weights")
        unknown = [nm for nm in names if nm.removesuffix(".npy") not in _SCHEMA
                   or not nm.endswith(".npy")]
        if unknown:
            shown = ", ".join(repr(u[:40]) for u in unknown[:5])
            fail(f"unknown key(s) {shown}{' ...' if len(unknown) > 5 else ''} "
                 f"(format_version {FORMAT_VERSION} has exactly: {', '.join(_SCHEMA)})")
        if len(set(names)) != len(names):
            fail("duplicate member names in the archive")
        total = sum(i.file_size for i in infos)
        if total > MAX_FILE_BYTES:
            fail(f"archive members total {total} bytes uncompressed "
                 f"(limit {MAX_FILE_BYTES}); not a weights file of the stated bounds")
        _check_npy_headers(path, fail)
        with np.load(path, allow_pickle=False) as z:
            if not isinstance(z, np.lib.npyio.NpzFile):
                fail("not an .npz archive")
            small = [k for k in z.files if k not in ("wbar_indices", "wbar_values",
                                                     "wbar_excitation")]
            for key in small:
                data[key] = z[key]
            _check_size_fields(data, fail)
            for key in z.files:
                if key not in data:
                    data[key] = z[key]
    except WeightsError:
        raise
    except (zipfile.BadZipFile, zlib.error, EOFError, OSError, ValueError, KeyError) as exc:
        fail(f"corrupt or truncated archive ({type(exc).__name__}: {exc})")

    missing = [k for k in _SCHEMA if k not in data]
    if missing:
        fail(f"missing key(s) {', '.join(missing)}")
    version = data["format_version"]
    if version.shape != () or version.dtype.kind not in "iu":
        fail("format_version must be an integer scalar")
    if int(version) not in SUPPORTED_VERSIONS:
        fail(f"unsupported format_version {int(version)} (supported: {SUPPORTED_VERSIONS})")
    n = data["lattice_lower"].size
    K = data["wbar_indices"].size
    b = data["prov_bag_paths"].size
    for key, (kinds, shape_fn) in _SCHEMA.items():
        arr = data[key]
        if arr.dtype.kind not in kinds:
            fail(f"key {key!r} has dtype {arr.dtype}, expected kind {kinds!r}")
        want = shape_fn(n, K, b)
        if arr.shape != want:
            fail(f"key {key!r} has shape {arr.shape}, expected {want}")
        if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
            fail(f"key {key!r} contains NaN or inf")

    m = int(data["lattice_m"])
    with np.errstate(over="ignore", invalid="ignore"):
        span = data["lattice_upper"] - data["lattice_lower"]
    if not np.all(np.isfinite(span)):          # e.g. bounds of +-1e308: the spacing overflows
        fail(f"invalid lattice (lattice_upper - lattice_lower is not a finite number: "
             f"bounds {data['lattice_lower'].tolist()} .. {data['lattice_upper'].tolist()})")
    try:
        check_lattice_size(m, n, float(data["lattice_truncation"]))
        lattice = Lattice(data["lattice_lower"], data["lattice_upper"], m,
                          data["lattice_widths"], float(data["lattice_truncation"]))
        check_lattice_size(m, n, n_local=lattice.n_local)
        ratio = lattice.widths / lattice.spacing
        if not (np.all(np.isfinite(lattice.spacing)) and np.all(ratio <= MAX_WIDTH_RATIO)):
            raise ValueError(f"widths / spacing up to {float(np.max(ratio)):.3g} "
                             f"(limit {MAX_WIDTH_RATIO:g})")
    except ValueError as exc:
        fail(f"invalid lattice ({exc})")
    N = m ** n
    idx = data["wbar_indices"].astype(np.int64)
    if K and (idx.min() < 0 or idx.max() >= N):
        fail(f"wbar_indices out of range [0, {N}) for m={m}, n={n}")
    # strictly increasing (as train writes them) is unique; otherwise count the distinct ones
    if K > 1 and not np.all(idx[1:] > idx[:-1]) and np.unique(idx).size != K:
        fail("wbar_indices are not unique")
    a, alpha, ts = float(data["a"]), float(data["alpha"]), float(data["ts"])
    if not 0 < abs(a) < 1:
        fail(f"a={a} outside 0 < |a| < 1")
    if not 0 < alpha < 2:
        fail(f"alpha={alpha} outside (0, 2)")
    if ts <= 0:
        fail(f"ts={ts} must be > 0")
    window = tuple(int(v) for v in data["prov_window"])
    n_samples = int(data["prov_n_samples"])
    if not 0 <= window[0] <= window[1] < max(n_samples, 1):
        fail(f"prov_window {window} inconsistent with prov_n_samples={n_samples}")
    if int(data["prov_n_trained"]) != K:
        fail(f"prov_n_trained={int(data['prov_n_trained'])} but {K} weights stored")
    if float(data["domain_reference"]) < 0 or float(data["domain_iota"]) < 0:
        fail("domain_reference and domain_iota must be >= 0")
    prov = Provenance(tuple(str(s) for s in data["prov_bag_paths"]),
                      tuple(str(s) for s in data["prov_bag_sha256"]), window,
                      str(data["prov_created_utc"]), n_samples, K)
    return DLWeights(lattice, a, alpha, data["P"].astype(np.float64),
                     data["B"].astype(np.float64), ts, idx,
                     data["wbar_values"].astype(np.float64),
                     data["wbar_excitation"].astype(np.float64),
                     float(data["domain_iota"]), float(data["domain_reference"]),
                     tuple(str(s) for s in data["state_names"]), prov)


def _check_npy_headers(path: str, fail) -> None:
    """Every member's npy header against the member's real uncompressed size, before numpy
    allocates what the header says: shape x itemsize must fit in the bytes that follow the
    header (ZipInfo.file_size, which the zip reader never exceeds), and the dtype must not
    hold Python objects.  Reads only the headers (numpy caps a header at 10,000 bytes)."""
    with zipfile.ZipFile(path) as zf:
        for info in zf.infolist():
            member = info.filename
            with zf.open(info) as f:
                try:
                    version = np.lib.format.read_magic(f)
                    if version == (1, 0):
                        shape, _, dtype = np.lib.format.read_array_header_1_0(f)
                    elif version in ((2, 0), (3, 0)):
                        shape, _, dtype = np.lib.format.read_array_header_2_0(f)
                    else:
                        raise ValueError(f"npy format version {version}")
                except ValueError as exc:
                    fail(f"corrupt or truncated archive (member {member!r}: bad npy header: "
                         f"{str(exc).splitlines()[0] if str(exc) else type(exc).__name__})")
                header_bytes = f.tell()
            if dtype.hasobject:
                fail(f"member {member!r}: dtype {dtype} holds Python objects (pickled "
                     f"arrays are refused)")
            nbytes = math.prod(int(d) for d in shape) * dtype.itemsize
            have = info.file_size - header_bytes
            if nbytes > have:
                fail(f"member {member!r}: npy header declares shape {tuple(shape)} of "
                     f"{dtype} = {nbytes} bytes, but the member holds {max(have, 0)} bytes "
                     f"of data (a lying header; limit {MAX_FILE_BYTES} bytes in all)")


def _check_size_fields(data: dict, fail) -> None:
    """Bounds from the small keys, before the (K,)-sized arrays are read."""
    for key in ("lattice_m", "lattice_lower", "lattice_truncation", "prov_n_trained"):
        if key not in data:
            fail(f"missing key {key}")
    m_arr, n = data["lattice_m"], data["lattice_lower"].size
    if m_arr.shape != () or m_arr.dtype.kind not in "iu":
        fail("key 'lattice_m' must be an integer scalar")
    t = data["lattice_truncation"]
    if t.shape != () or t.dtype.kind != "f":
        fail("key 'lattice_truncation' must be a float scalar")
    try:
        check_lattice_size(int(m_arr), int(n), float(t))
    except ValueError as exc:
        fail(f"invalid lattice ({exc})")


STR_STATE_NAMES = STATE_NAMES


def require_state_weights(w: DLWeights, path) -> DLWeights:
    """WeightsError unless w is for the STR state (u1, u2, x, y, z) in that order (a node
    that feeds 5-D TrunkState rows refuses, e.g., 4-D weights at start, not at a sample)."""
    if w.n != len(STR_STATE_NAMES) or tuple(w.state_names) != STR_STATE_NAMES:
        raise WeightsError(f"weights file {os.fspath(path)!r}: lattice over {w.n} state(s) "
                           f"{list(w.state_names)}; the STR state is 5-D "
                           f"{list(STR_STATE_NAMES)}")
    return w
