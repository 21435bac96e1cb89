"""Crash-safe writes leave either the old file or the new one, never a partial file."""

import json
import math
from pathlib import Path

import numpy as np
import pytest

from submodels.io import atomic_open, jsonable, write_json_atomic


def test_failed_write_keeps_previous_version_and_leaves_no_temp(tmp_path):
    target = tmp_path / "out.json"
    write_json_atomic(target, {"v": 1})
    with pytest.raises(RuntimeError):
        with atomic_open(target) as fh:
            fh.write('{"v": 2, "half')
            raise RuntimeError("crash mid-write")
    assert target.read_text().strip() == '{\n  "v": 1\n}'
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.json"]


def test_non_finite_numbers_are_refused(tmp_path):
    with pytest.raises(ValueError):
        write_json_atomic(tmp_path / "x.json", {"v": float("nan")})
    assert not (tmp_path / "x.json").exists()


def test_written_files_get_ordinary_permissions(tmp_path):
    import os

    path = write_json_atomic(tmp_path / "perm.json", {"v": 1})
    mask = os.umask(0)
    os.umask(mask)
    assert (path.stat().st_mode & 0o777) == (0o666 & ~mask)


def test_jsonable_is_the_one_encoding_with_one_nan_policy(tmp_path):
    value = {1: (np.float32(1.5), np.int64(3), np.bool_(True), Path("a/b"), None, "x", 2.0),
             "arr": np.array([[1.0, np.nan], [np.inf, -2.0]]), "nan": float("nan"), "inf": np.float64("-inf")}
    plain = jsonable(value)
    assert plain == {"1": [1.5, 3, True, "a/b", None, "x", 2.0], "arr": [[1.0, None], [None, -2.0]],
                     "nan": None, "inf": None}
    assert type(plain["1"][0]) is float and type(plain["1"][1]) is int and type(plain["1"][2]) is bool
    write_json_atomic(tmp_path / "ok.json", plain)                      # strict JSON: nothing refused
    named = jsonable([math.nan, math.inf, -math.inf, np.float32("nan"), 0.5], non_finite="name")
    assert named == ["nan", "inf", "-inf", "nan", 0.5]
    assert json.loads(json.dumps(named, allow_nan=False)) == named
    assert jsonable(object) == str(object)
    with pytest.raises(ValueError, match="non_finite"):
        jsonable(1.0, non_finite="NaN")
