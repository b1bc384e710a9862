"""Files written atomically: a process killed mid-write leaves the previous file (or none), never a
truncated one. The one writer every package uses for its result files (`envs` is the layer below
`experiments`, `benchmarks` and `studies`).

    write_json_atomic(path, obj)             # JSON, indent 1, sorted keys
    write_text_atomic(path, text)
    write_npz_atomic(path, arrays)           # np.savez_compressed (compressed=False: np.savez)
    with atomic_open(path, "wb") as f: ...   # anything else that writes to a file object (figures)
"""
from __future__ import annotations

import contextlib
import json
import os

__all__ = ["atomic_open", "write_json_atomic", "write_text_atomic", "write_npz_atomic"]


@contextlib.contextmanager
def atomic_open(path: str, mode: str = "w"):
    """A file object for `path` (`mode` 'w' or 'wb'), its folder made if missing: writes go to
    `PATH.tmp-<pid>`, which is flushed to disk and renamed over `path` when the block ends; an exception
    in the block removes it and leaves `path` as it was."""
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_open: mode must be 'w' or 'wb', got {mode!r}")
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = f"{path}.tmp-{os.getpid()}"
    try:
        with open(tmp, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.remove(tmp)
        raise


def write_text_atomic(path: str, text: str) -> None:
    """`text` to `path`, atomically (`atomic_open`)."""
    with atomic_open(path, "w") as f:
        f.write(text)


def write_json_atomic(path: str, obj, indent: int | None = 1, sort_keys: bool = True) -> None:
    """`obj` as JSON (`json.dumps(obj, indent=indent, sort_keys=sort_keys)`) to `path`, atomically
    (`atomic_open`)."""
    write_text_atomic(path, json.dumps(obj, indent=indent, sort_keys=sort_keys))


def write_npz_atomic(path: str, arrays: dict, compressed: bool = True) -> None:
    """{name: array} to `path` as `np.savez_compressed` (`compressed=False`: `np.savez`) writes it,
    atomically (`atomic_open`). The name is used as given (no '.npz' appended)."""
    import numpy as np
    with atomic_open(path, "wb") as f:
        (np.savez_compressed if compressed else np.savez)(f, **arrays)
