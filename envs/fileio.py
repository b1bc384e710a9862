"""Files written atomically: a process killed mid-write leaves the previous file (or none), never a
truncated one. The one writer every package uses for JSON and small text files (`envs` is the layer
below `experiments`, `benchmarks` and `studies`).

    write_json_atomic(path, obj)             # JSON, indent 1, sorted keys
    write_text_atomic(path, text)
"""
from __future__ import annotations

import json
import os

__all__ = ["write_json_atomic", "write_text_atomic"]


def write_text_atomic(path: str, text: str) -> None:
    """`text` to `path`, its folder made if missing: written to `PATH.tmp-<pid>`, flushed to disk, then
    renamed over `path`."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def write_json_atomic(path: str, obj, indent: int | None = 1, sort_keys: bool = True) -> None:
    """`obj` as JSON (`json.dumps(obj, indent=indent, sort_keys=sort_keys)`) to `path`, atomically
    (`write_text_atomic`)."""
    write_text_atomic(path, json.dumps(obj, indent=indent, sort_keys=sort_keys))
