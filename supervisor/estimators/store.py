"""A folder of an estimate's JSON reports and raw arrays, each written atomically: the
cache of estimates (``Folder.cached``, the one load-or-fit of every estimator that
caches), and the files a run keeps of its own."""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

T = TypeVar("T")

Arrays = dict[str, np.ndarray]
Fit = tuple[T, dict[str, Any], list[Arrays]]
"""What a fit gives ``Folder.cached``: its value, the record to keep, and the arrays to keep
beside it."""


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

    def cached(
        self,
        name: str,
        load: Callable[[dict[str, Any], list[Arrays]], T],
        fit: Callable[[], Fit[T]],
        arrays: Sequence[str] = (),
    ) -> T:
        """What the record ``name`` and the ``.npz`` files ``arrays`` beside it hold, by
        ``load(record, [arrays, ...])``; where any is missing, ``fit()``'s
        ``(value, record, [arrays, ...])``, written here (the arrays first, the record last:
        a record is found only with its arrays) and its value returned."""
        record = self.read_json(name)
        if record is not None and all(self.file(a).exists() for a in arrays):
            return load(record, [read_arrays(self.file(a)) for a in arrays])
        value, record, written = fit()
        for a, data in zip(arrays, written, strict=True):
            self.write_arrays(a, data)
        self.write_json(name, record)
        return value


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
