"""tvf_mesh.deploy.experiment: the grid, durable rows, resuming, metrics, table and plot."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tvf_mesh.deploy import experiment as ex


def _cells() -> list[ex.Cell]:
    return ex.grid([0.0, 0.02], [0.0, 0.1], [0.0], ["none", "derivative"], 1)


def _runner(calls: list[str], fail_after: int | None = None) -> ex.Runner:
    def run(cell: ex.Cell, out: Path) -> dict[str, Any]:
        if fail_after is not None and len(calls) >= fail_after:
            raise KeyboardInterrupt  # the user's Ctrl-C in the middle of the grid
        calls.append(cell.key)
        e = 0.2 + 50 * cell.delay * (0.4 if cell.compensation == "derivative" else 1.0) + cell.loss
        return {"error_ss": e, "t_conv": 10.0 + cell.delay * 100, "error_last_10s": e, "c_bounded": True}

    return run


def test_grid_is_the_product_with_stable_keys() -> None:
    cells = _cells()
    assert len(cells) == 8
    assert len({c.key for c in cells}) == 8
    assert cells[0].key == "d0ms_l0pct_j0ms_none_r0"
    assert ex.Cell(0.02, 0.1, 0.002, "derivative", 2).key == "d20ms_l10pct_j2ms_derivative_r2"
    assert ex.Cell(0.02, 0.1, 0.0, "none", 2).impairment(7).seed == 9
    with pytest.raises(ex.ExperimentError, match="expected at least one delay"):
        ex.grid([], [0.0], [0.0], ["none"], 1)


def test_interrupted_grid_resumes_with_the_finished_rows_kept(tmp_path: Path) -> None:
    calls: list[str] = []
    with pytest.raises(KeyboardInterrupt):
        ex.run_grid(_cells(), tmp_path, {"sim": _runner(calls, fail_after=3)}, 0)
    rows = ex.read_rows(tmp_path / "results.csv")
    assert [r["cell"] for r in rows] == calls == [c.key for c in _cells()[:3]]
    calls2: list[str] = []
    notes: list[str] = []
    rows = ex.run_grid(_cells(), tmp_path, {"sim": _runner(calls2)}, 0, lambda d, t, n: notes.append(n))
    assert calls2 == [c.key for c in _cells()[3:]]  # only what was missing
    assert len(rows) == 8 and notes[0].startswith("3 of 8 runs already in")
    assert ex.run_grid(_cells(), tmp_path, {"sim": _runner(calls2)}, 0) == rows  # nothing left to do
    assert len(calls2) == 5


def test_results_of_another_format_are_refused(tmp_path: Path) -> None:
    (tmp_path / "results.csv").write_text("a,b\n1,2\n")
    with pytest.raises(ex.ExperimentError, match="expected a results file with columns"):
        ex.run_grid(_cells(), tmp_path, {"sim": _runner([])}, 0)


def test_convergence_time_and_steady_state() -> None:
    t = np.arange(0.0, 10.0, 0.5)
    err = np.where(t < 4.0, 5.0, 0.3)
    err[12] = 1.5  # t = 6: one excursion
    assert ex.convergence_time(t, err, 1.0, 10.0) == pytest.approx(6.5)
    assert ex.convergence_time(t, err, 2.0, 10.0) == pytest.approx(4.0)
    assert ex.convergence_time(t, np.full(t.shape, 3.0), 1.0, 10.0) is None
    m = {"segments": [{"max_last_10s": 0.4}, {"max_last_10s": 0.7}], "tracking_error_max_last_10s": 0.5}
    assert ex.steady_state(m) == 0.7


def test_table_and_plot(tmp_path: Path) -> None:
    ex.run_grid(_cells(), tmp_path, {"sim": _runner([]), "net": _runner([])}, 0)
    rows = ex.read_rows(tmp_path / "results.csv")
    assert len(rows) == 16
    out = ex.write_outputs(rows, tmp_path)
    table = Path(out["table"]).read_text().splitlines()
    assert table[0].startswith("| delay ms | loss % | jitter ms | compensation | net error")
    assert len(table) == 2 + 8
    line = next(x for x in table if x.startswith("| 20 | 10 | 0 | derivative |"))
    assert "| 0.7 |" in line and line.rstrip().endswith("| 1.00 |")  # 0.2 + 0.4 + 0.1; net = sim
    assert Path(out["plot"]).stat().st_size > 20_000
