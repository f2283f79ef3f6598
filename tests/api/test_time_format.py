"""``rfc3339_ms`` (one value, integer arithmetic) is exactly ``rfc3339_ms_each`` (numpy) for one
value: the live stream and the REST API must print the same point with the same time."""

from __future__ import annotations

import numpy as np

from app.common.time import rfc3339_ms, rfc3339_ms_each


def test_one_value_formats_as_the_vectorised_path() -> None:
    rng = np.random.default_rng(1)
    whole_s = np.round(rng.uniform(0, 2e9, 2000))
    values = np.concatenate([
        rng.uniform(-1e10, 2e10, 20000),  # 1653 to 2603
        whole_s + 0.0005, whole_s + 0.0015, whole_s + 0.9995,  # halves of a millisecond
        [0.0, -0.0005, 1e-4, -1.0, 253402300799.999],  # the epoch, before it, the last ms of 9999
    ])
    expected = rfc3339_ms_each(values)
    assert [rfc3339_ms(float(value)) for value in values] == expected
    assert rfc3339_ms(1766044800.25) == "2025-12-18T08:00:00.250Z"
