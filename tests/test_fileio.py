"""fileio: strict JSON values out of what the loop and the bench hold."""

from __future__ import annotations

import enum
import json
import math

import numpy as np

from sdc_hil.fileio import finite_or_null


class _Word(enum.IntEnum):
    ENABLE = 15


def test_finite_or_null_turns_non_finite_numbers_into_null_at_any_depth() -> None:
    value = {"a": [1.0, math.nan, np.float64(math.inf), (np.int64(3), True, None, "s")],
             "b": np.array([1.0, np.nan]), "c": {"d": -math.inf, "e": np.float32(0.5)},
             "word": _Word.ENABLE}
    out = finite_or_null(value)
    assert out == {"a": [1.0, None, None, [3, True, None, "s"]], "b": [1.0, None],
                   "c": {"d": None, "e": 0.5}, "word": 15}
    assert type(out["a"][3][0]) is int and type(out["c"]["e"]) is float
    assert json.dumps(out, allow_nan=False)  # strict JSON now
    assert json.loads(json.dumps(out))["word"] == 15
