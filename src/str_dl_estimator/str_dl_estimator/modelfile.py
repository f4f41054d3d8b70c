"""What the small linear model files (.npz: ARX, OE) share: their digest (the one of
:func:`.weights.digest`), their provenance keys, and their checked read.

A model file is an npz: ``model_kind``, ``format_version``, the model's
own arrays, and ``prov_*`` provenance keys that the digest leaves out (a deterministic
retraining on the same bags gives the same digest although the file's bytes differ).
"""

from __future__ import annotations

import datetime as _dt
import os
import zipfile
from typing import Callable, NoReturn

import numpy as np

from .weights import Provenance, WeightsError


def provenance_arrays(p: Provenance) -> dict:
    """The ``prov_*`` keys of a small model file (created now if ``p`` has no time)."""
    return dict(
        prov_bag_paths=np.array(p.bag_paths, dtype=str).reshape(-1),
        prov_bag_sha256=np.array(p.bag_sha256, dtype=str).reshape(-1),
        prov_created_utc=np.array(p.created_utc or _dt.datetime.now(_dt.timezone.utc)
                                  .isoformat(timespec="seconds"), dtype=str),
        prov_n_samples=np.int64(p.n_samples))


def provenance_of(d: dict) -> Provenance:
    """The Provenance of a file read by :func:`read_checked`."""
    return Provenance(bag_paths=tuple(str(s) for s in d["prov_bag_paths"].reshape(-1)),
                      bag_sha256=tuple(str(s) for s in d["prov_bag_sha256"].reshape(-1)),
                      created_utc=str(d["prov_created_utc"]),
                      n_samples=int(d["prov_n_samples"]))


def failer(path) -> Callable[[str], NoReturn]:
    """fail(msg): WeightsError naming the model file."""
    def fail(msg: str) -> NoReturn:
        raise WeightsError(f"model file {path!r}: {msg}")
    return fail


def read_checked(path, *, label: str, kind: str, version: int, keys: set, kinds: dict,
                 scalars: tuple, max_bytes: int) -> dict:
    """The arrays of the ``label`` model file at ``path``, checked before use: exactly
    ``keys`` (no pickles), members within ``max_bytes`` before anything is loaded, each
    key of the dtype kind ``kinds`` gives, ``scalars`` 0-d, and ``model_kind`` /
    ``format_version`` equal to ``kind`` / ``version``.  Any problem -> WeightsError
    naming the file."""
    path = os.fspath(path)
    fail = failer(path)
    try:
        with zipfile.ZipFile(path) as zf:
            infos = zf.infolist()
        found = {i.filename.removesuffix(".npy") for i in infos}
        if found != keys:
            fail(f"{label} keys {sorted(found ^ keys)} missing or unknown")
        if sum(i.file_size for i in infos) > max_bytes:
            fail(f"members exceed {max_bytes} bytes; not an {label} model of the stated bounds")
        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
    except (OSError, zipfile.BadZipFile, ValueError, EOFError) as exc:
        fail(f"cannot be read ({exc})")
    bad = [k for k, dk in kinds.items() if d[k].dtype.kind not in dk]
    if bad:
        fail(f"key(s) {bad} of the wrong type (expected {[kinds[k] for k in bad]} dtypes)")
    if any(d[k].shape != () for k in scalars):
        fail(f"{[k for k in scalars if d[k].shape != ()]} must be scalars")
    if str(d["model_kind"]) != kind or int(d["format_version"]) != version:
        fail(f"model_kind {d['model_kind']!s} version {d['format_version']!s}: expected "
             f"{kind} version {version}")
    return d
