"""Every checkpoint version ever written still loads as it did: frozen checkpoints written by the
code of each version's time (tests/fusion/data/make_old_checkpoints.py says how), compared field
by field with what ``from_bytes`` restored from them then (versions 1-7: main 597e7a0, before the
layout table; 8 and 9: the trees that introduced them). A new version adds its own the same way.
One entry is derived rather than defaulted: the log odds of the learnt R scale (version 9) load,
for older versions, as the odds their alpha and beta imply (``ekf._log_odds_of``), the filter's
and its copy's."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from fusion import _kernel as K
from fusion import ekf
from fusion.ekf import BadgeFilter

_DOC = json.loads((Path(__file__).parent / "data" / "old_checkpoints.json").read_text())
_CASES = [
    pytest.param(int(version), cp, id=f"v{version}-after-{cp['after_uplink']}-{len(cp['hex']) // 2}B")
    for version, entry in _DOC["versions"].items()
    for cp in entry["checkpoints"]
]
_RANGES = {"FS_STYLE_BANK": K.STYLE_SLOTS * K.STYLE_SLOT_SIZE, "FS_SH_X": 5, "FS_SH_P": 25,
           "FS_SH_FS": K.N_FS_FILTER, "FS_SH_IS": K.N_IS}


def _restored(f: BadgeFilter) -> dict[str, object]:
    """The filter's state by field name, as the reference file has it."""
    fs = f._fs[0]
    state: dict[str, object] = {"x": f._x[0].tolist(), "P": f._p[0].reshape(25).tolist()}
    for name in dir(K):
        index = getattr(K, name)
        if name.startswith("FS_") and isinstance(index, int):
            state[name] = fs[index:index + _RANGES.get(name, 1)].tolist()
        elif name.startswith("IS_"):
            state[name] = int(f._is[0, index])
    return state


def test_every_version_is_covered() -> None:
    versions = {int(v) for v in _DOC["versions"]}
    assert versions == set(range(1, max(versions) + 1)) and max(versions) >= 7
    # with and without a carried copy where the version has one
    for version in sorted(v for v in _DOC["versions"] if int(v) >= 6):
        sizes = {len(cp["hex"]) // 2 for cp in _DOC["versions"][version]["checkpoints"]}
        # (from version 8 the copy's size varies: the entries that differ from the filter's)
        assert min(sizes) == ekf._LAYOUTS[int(version)].struct.size and len(sizes) >= 2, (version, sizes)


@pytest.mark.parametrize(("version", "checkpoint"), _CASES)
def test_an_old_checkpoint_restores_as_it_did(version: int, checkpoint: dict) -> None:
    data = bytes.fromhex(checkpoint["hex"])
    assert data[0] == version
    f = BadgeFilter.from_bytes(data)
    now = _restored(f)
    reference = dict(checkpoint["restored_by_main"])
    if version < 9:
        noise = [0.0] * K.N_FS_FILTER
        noise[K.FS_R_ALPHA], noise[K.FS_R_BETA] = reference["FS_R_ALPHA"][0], reference["FS_R_BETA"][0]
        reference["FS_R_LOG_ODDS"] = [ekf._log_odds_of(noise, f.config)]
        if reference["FS_SH_ACTIVE"] == [1.0]:
            copy_fs = reference["FS_SH_FS"]
            reference["FS_SH_FS"] = [*copy_fs, ekf._log_odds_of(copy_fs, f.config)]
    for name, value in now.items():
        if name not in reference:  # a field newer than the reference: its default for old data
            assert value == 0 or value == [0.0] * len(value), name  # type: ignore[arg-type]
            continue
        expected = reference[name]
        if isinstance(value, list):
            # bit for bit; a range that has grown since (the copy's integer state): new entries 0
            assert value[:len(expected)] == expected, name
            assert all(v == 0.0 for v in value[len(expected):]), name
        else:
            assert value == expected, name
    # and it goes on as the current version, restoring to the same state
    again = BadgeFilter.from_bytes(f.to_bytes())
    assert f.to_bytes()[0] == ekf._CHECKPOINT_VERSION
    np.testing.assert_array_equal(again._fs, f._fs)
    np.testing.assert_array_equal(again._is, f._is)
    np.testing.assert_array_equal(again._x, f._x)
    np.testing.assert_array_equal(again._p, f._p)


@pytest.mark.parametrize(("version", "checkpoint"), _CASES)
def test_an_old_checkpoint_of_another_length_is_refused(version: int, checkpoint: dict) -> None:
    data = bytes.fromhex(checkpoint["hex"])
    for wrong in (data[:-1], data + b"\x00"):
        with pytest.raises(ValueError, match=f"version {version}"):
            BadgeFilter.from_bytes(wrong)


def test_the_current_layout_writes_every_field() -> None:
    # a field defined but left out of the current row would silently reset on every checkpoint
    assert {name for name, _ in ekf._CHECKPOINT.fields} == set(ekf._FIELDS)
    assert sorted(ekf._LAYOUTS) == list(range(1, ekf._CHECKPOINT_VERSION + 1))


def test_a_row_can_convert_what_defaults_cannot() -> None:
    # a row's conversion sees the restored state (absent fields at their defaults) and the config
    def origin_alone_when_uninitialised(lists: ekf._Lists, config: object) -> None:
        lists[3][K.IS_ORIGIN_ALONE] = 0 if lists[3][K.IS_INITIALISED] else 1

    row = ekf._Layout(5, ekf._LAYOUTS[5].fields_names(), convert=origin_alone_when_uninitialised)
    data = bytes.fromhex(_DOC["versions"]["5"]["checkpoints"][0]["hex"])
    plain = ekf._LAYOUTS[5].restore(data)
    converted = row.restore(data)
    assert row.convert is not None
    row.convert(converted, BadgeFilter().config)
    assert converted[2] == plain[2] and converted[0] == plain[0] and converted[1] == plain[1]
    assert [a for i, a in enumerate(converted[3]) if i != K.IS_ORIGIN_ALONE] == [
        a for i, a in enumerate(plain[3]) if i != K.IS_ORIGIN_ALONE]
    assert plain[3][K.IS_ORIGIN_ALONE] == 0 and converted[3][K.IS_ORIGIN_ALONE] == (0 if plain[3][0] else 1)


@pytest.mark.parametrize("carried", [False, True])
def test_every_entry_of_the_state_survives_a_checkpoint(carried: bool) -> None:
    # distinct values everywhere (a float32-exact one in each float entry, the style bank's
    # precision; flags 0/1): an entry the current layout forgot would come back 0
    f = BadgeFilter()
    rng = np.random.default_rng(3)
    f._x[0] = rng.normal(size=5)
    p = rng.normal(size=(5, 5))
    f._p[0] = p + p.T
    f._fs[0] = np.arange(K.N_FS) + 0.25
    f._fs[0, K.FS_SH_ACTIVE] = 1.0 if carried else 0.0
    sh_p = rng.normal(size=(5, 5))
    f._fs[0, K.FS_SH_P:K.FS_SH_P + 25] = (sh_p + sh_p.T).reshape(25)
    f._fs[0, K.FS_SH_IS:K.FS_SH_IS + K.N_IS] = np.arange(K.N_IS) + 100.0
    f._fs[0, K.FS_SH_IS + K.IS_INITIALISED:K.FS_SH_IS + K.IS_HAS_TIME + 1] = 1.0
    f._is[0] = np.arange(K.N_IS) + 7
    f._is[0, K.IS_INITIALISED:K.IS_HAS_TIME + 1] = 1
    if not carried:  # nothing of a copy is kept while none is carried
        f._fs[0, K.FS_SH_ACTIVE + 1:] = 0.0
    g = BadgeFilter.from_bytes(f.to_bytes())
    for name in ("_x", "_p", "_fs", "_is"):
        np.testing.assert_array_equal(getattr(g, name), getattr(f, name), err_msg=name)
