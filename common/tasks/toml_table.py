"""One TOML table read with every error naming ``path.key`` (``KpamError(INVALID_FIELD)``)."""

from __future__ import annotations

from typing import Any

import numpy as np

from common.errors import ErrorCode, KpamError

MIN_NORM = 1e-9  # [-] or [m] shortest axis, normal or keypoint separation accepted


def invalid(path: str, why: str) -> KpamError:
    return KpamError(ErrorCode.INVALID_FIELD, f"{path}: {why}")


class TomlTable:
    """Reads one TOML table, naming ``path.key`` in every error; ``done()`` refuses unknown keys."""

    def __init__(self, data: Any, path: str):
        if not isinstance(data, dict):
            raise invalid(path, f"expected a table, got {type(data).__name__}")
        self.data, self.path, self.used = data, path, set()

    def get(self, key: str, default: Any = ...) -> Any:
        self.used.add(key)
        if key not in self.data:
            if default is ...:
                raise invalid(f"{self.path}.{key}", "missing; add it")
            return default
        return self.data[key]

    def text(self, key: str, default: Any = ...) -> str:
        value = self.get(key, default)
        if not isinstance(value, str) or not value:
            raise invalid(f"{self.path}.{key}", f"expected a non-empty string, got {value!r}")
        return value

    def names(self, key: str, default: Any = ...) -> tuple[str, ...]:
        value = self.get(key, default)
        if not isinstance(value, list) or not all(isinstance(v, str) and v for v in value):
            raise invalid(f"{self.path}.{key}", f"expected a list of names, got {value!r}")
        if len(set(value)) != len(value):
            raise invalid(f"{self.path}.{key}", f"names repeat in {value}")
        return tuple(value)

    def number(self, key: str, default: Any = ..., lo: float = 0.0) -> float:
        value = self.get(key, default)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value) or value < lo:
            raise invalid(f"{self.path}.{key}", f"expected a finite number >= {lo}, got {value!r}")
        return float(value)

    def vectors(self, key: str, shape: tuple[int, ...], default: Any = ..., nonzero: bool = False) -> np.ndarray:
        value = self.get(key, default)
        try:
            arr = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            arr = np.zeros(0)
        if arr.shape != shape or not np.isfinite(arr).all():
            raise invalid(f"{self.path}.{key}", f"expected finite numbers of shape {shape}, got {value!r}")
        if nonzero and np.linalg.norm(arr) < MIN_NORM:
            raise invalid(f"{self.path}.{key}", "zero-length direction; give a nonzero vector")
        return arr

    def done(self) -> None:
        unknown = sorted(set(self.data) - self.used)
        if unknown:
            raise invalid(self.path, f"unknown keys {unknown}")
