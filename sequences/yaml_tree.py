"""A parsed yaml file whose reads name the file and the dotted key path of whatever is missing or wrong.

The calibration readers (DSEC ``cam_to_cam.yaml``, MVSEC's Kalibr camchain) share it; each passes the
advice its users need when the file or a key is missing.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import yaml

from core.errors import InputError
from geometry.se3 import check_rigid, make_pose


class YamlTree:
    """A yaml mapping read from ``path``.

    Args:
        path: the file.
        not_found: the message when the file does not exist (the path is added in front).
        expected: what the file should be, for parse errors (e.g. "the DSEC cam_to_cam.yaml").
        missing_key_advice: appended to "missing key '<key>'" messages.
        parse_hint: whether parse errors also say what the file should be.
    """

    def __init__(
        self, path: Path, *, not_found: str, expected: str, missing_key_advice: str, parse_hint: bool
    ):
        self.path = path
        self._missing_key_advice = missing_key_advice
        if not path.is_file():
            raise InputError(not_found.format(path=path))
        try:
            self.tree = yaml.safe_load(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
            hint = f". Expected {expected}." if parse_hint else ""
            raise InputError(f"Cannot parse {path} as yaml: {exc}{hint}") from exc
        if not isinstance(self.tree, dict):
            raise InputError(f"{path} is not a yaml mapping; expected {expected}.")

    def has(self, key: str) -> bool:
        node: Any = self.tree
        for part in key.split("."):
            if not isinstance(node, dict) or part not in node:
                return False
            node = node[part]
        return True

    def get(self, key: str) -> Any:
        if not self.has(key):
            raise InputError(f"{self.path}: missing key '{key}'. {self._missing_key_advice}")
        node: Any = self.tree
        for part in key.split("."):
            node = node[part]
        return node

    def array(self, key: str, shape: tuple[int, ...]) -> np.ndarray:
        value = self.get(key)
        try:
            a = np.array(value, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise InputError(f"{self.path}: '{key}' must be numeric, got {value!r}") from exc
        if a.shape != shape or not np.all(np.isfinite(a)):
            raise InputError(f"{self.path}: '{key}' must be a finite array of shape {shape}, got {value!r}")
        return a

    def rigid(self, key: str) -> np.ndarray:
        return check_rigid(self.array(key, (4, 4)), name=f"{self.path}: '{key}'", atol=1e-5)

    def rotation(self, key: str) -> np.ndarray:
        R = self.array(key, (3, 3))
        check_rigid(make_pose(R, np.zeros(3)), name=f"{self.path}: '{key}'", atol=1e-5)
        return R
