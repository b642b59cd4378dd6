"""Study horizon's rows: both regimes, both feedback settings, the --regime filter."""

from __future__ import annotations

from pathlib import Path

from studies import horizon


def _by_regime(tl):
    out: dict[str, list[str]] = {}
    for key, p in tl:
        if p["task"] == "run":
            out.setdefault(horizon._regime_of(key), []).append(key)
    return out


def test_default_rows_cover_both_regimes_with_the_tick_qp_in_each(tmp_path: Path):
    tl = horizon.tasks(False, tmp_path)
    params = dict(tl)
    assert len(params) == len(tl)  # unique keys
    rows = _by_regime(tl)
    assert set(rows) == {"kinematic", "dynamic", "dynamic, measured feedback"}
    for reg, keys in rows.items():
        assert any(horizon.GREEDY in k for k in keys), reg
        for mode in horizon.MODES:
            assert any(f"__{mode}__N" in k for k in keys), (reg, mode)
    for key in rows["dynamic"]:
        p = params[key]
        assert p["regime"] == "dynamic" and p["dynamics"]["feedback"] == "reference"
    for key in rows["dynamic, measured feedback"]:
        assert params[key]["dynamics"]["feedback"] == "measured"
    for key in rows["kinematic"]:
        assert "regime" not in params[key]
    # every run has its problem's reference in the task list
    refs = {p["problem"] for _, p in tl if p["task"] == "reference"}
    assert {params[k]["problem"] for keys in rows.values() for k in keys} <= refs


def test_regime_filter_and_quick(tmp_path: Path):
    assert set(_by_regime(horizon.tasks(False, tmp_path, "kinematic"))) == {"kinematic"}
    dyn = _by_regime(horizon.tasks(False, tmp_path, "dynamic"))
    assert set(dyn) == {"dynamic", "dynamic, measured feedback"}
    quick = _by_regime(horizon.tasks(True, tmp_path))
    assert set(quick) == {"kinematic", "dynamic"}
    assert all("__N1" in k or "__N5" in k or horizon.GREEDY in k for ks in quick.values() for k in ks)
