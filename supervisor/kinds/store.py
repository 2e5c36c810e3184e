"""A folder of an estimate's JSON reports and raw arrays, each written atomically: the
cache of estimates, and the files a run keeps of its own."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np


class Folder:
    def __init__(self, path: Path) -> None:
        self.path = path

    def file(self, name: str) -> Path:
        return self.path / name

    def read_json(self, name: str) -> dict[str, Any] | None:
        path = self.file(name)
        return json.loads(path.read_text()) if path.exists() else None

    def write_json(self, name: str, data: dict[str, Any]) -> None:
        path = self.file(name)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(json.dumps(data, indent=2))
        os.replace(tmp, path)

    def write_arrays(self, name: str, arrays: dict[str, np.ndarray]) -> None:
        write_arrays(self.file(name), arrays)


def write_arrays(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """``arrays`` as an ``.npz`` at ``path``, atomically."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".{os.getpid()}.tmp.npz")
    data: dict[str, Any] = dict(arrays)  # Any: savez's keywords include a bool
    np.savez(tmp, **data)
    os.replace(tmp, path)


def read_arrays(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as data:
        return {k: data[k] for k in data.files}
