"""Byte-reproducible writers for the official file formats (SMPL-X ``.npz``, MANO ``.pkl``) and file checksums."""

from __future__ import annotations

import io
import pickle
import zipfile
from pathlib import Path

import numpy as np

_FIXED_TIME = (1980, 1, 1, 0, 0, 0)  # zip entries carry no build time, so two builds give the same bytes


def write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Like ``np.savez_compressed`` but deterministic: fixed entry order and timestamps."""
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=6) as zf:
        for name in sorted(arrays):
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_FIXED_TIME)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            member = io.BytesIO()
            np.lib.format.write_array(member, np.ascontiguousarray(arrays[name]), allow_pickle=False)
            zf.writestr(info, member.getvalue(), compresslevel=6)
    path.write_bytes(buf.getvalue())


def write_pkl(path: Path, content: dict[str, np.ndarray | str]) -> None:
    """A plain pickle of numpy arrays and strings (no chumpy, no scipy), protocol 4, sorted keys."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(pickle.dumps({k: content[k] for k in sorted(content)}, protocol=4))


