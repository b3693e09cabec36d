"""The TDoA cells of `uwbquad bench nlos` (bench/nlos.py): flown in TDoA mode by every estimator, with
the two-way goals printed for them beside their measured values."""

from __future__ import annotations

from pathlib import Path

from uwbquad.bench import nlos
from uwbquad.common.config import StackConfig


def test_tdoa_cells_fly_in_tdoa_mode_with_the_two_way_goals(tmp_path: Path) -> None:
    names = [sc.name for sc in nlos.tdoa_scenarios()]
    assert names == ["tdoa_los", "tdoa_nlos1_b0.3", "tdoa_nlos1_b1", "tdoa_nlos2", "tdoa_outage"]
    assert set(names) <= {sc.name for sc in nlos.scenarios()}
    assert all(sc.change(StackConfig()).uwb.mode == "tdoa" for sc in nlos.tdoa_scenarios())
    results = nlos.run(StackConfig(), [0], 6.0, jobs=1, out=tmp_path, only=["tdoa_los"], progress=False)
    cell = results["cells"]["tdoa_los"]["estimators"]
    assert set(cell) == set(nlos.ESTIMATORS) and all(c["divergences"] == 0 for c in cell.values())
    goals = results["goals"]
    assert goals and all(g["goal"].startswith("TDoA: ") for g in goals)  # no two-way cell flown: no two-way goal
    los = next(g for g in goals if g["goal"].startswith("TDoA: line of sight"))
    assert los["measured"] == cell[nlos.ROBUST]["rmse"]["value"] < 0.1
    assert "TDoA: line of sight" in (tmp_path / "table.md").read_text()
