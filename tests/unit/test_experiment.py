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


def _replayed(calls: list[str]) -> ex.Runner:
    """A networked runner whose runs are 1.25x their own replay at 30 % loss, 1.0x elsewhere."""
    base = _runner(calls)

    def run(cell: ex.Cell, out: Path) -> dict[str, Any]:
        m = base(cell, out)
        return {**m, "replay_error_last_10s": m["error_last_10s"] / (1.25 if cell.loss >= 0.3 else 1.0),
                "replay_coverage": 1.0}

    return run


def test_the_table_has_each_networked_cell_against_its_replay(tmp_path: Path) -> None:
    cells = ex.grid([0.02], [0.0, 0.3], [0.0], ["derivative"], 2)
    rows = ex.run_grid(cells, tmp_path, {"sim": _runner([]), "net": _replayed([])}, 0)
    assert {r["replay_coverage"] for r in rows if r["kind"] == "net"} == {"1"}
    table = ex.summary_table(rows).splitlines()
    assert table[0].rstrip().endswith("| network / sim | network / replay |")
    assert table[1].count("---") == 4 + 4 + 2
    assert next(x for x in table if x.startswith("| 20 | 0 |")).rstrip().endswith("| 1.00 | 1.000 |")
    assert next(x for x in table if x.startswith("| 20 | 30 |")).rstrip().endswith("| 1.250 |")


def test_a_results_file_from_before_the_replay_columns_resumes(tmp_path: Path) -> None:
    """Its header has no replay columns: resumed rows keep to it (nothing shifts), and the table
    leaves the replay column out while no row has one."""
    cells = _cells()
    ex.run_grid(cells[:2], tmp_path, {"net": _runner([])}, 0)
    csv_path = tmp_path / "results.csv"
    lines = csv_path.read_text().splitlines()
    header = lines[0].split(",")
    assert header == ex.FIELDS + ex.REPLAY_FIELDS
    old = [",".join(ex.FIELDS)] + [",".join(x.split(",")[: len(ex.FIELDS)]) for x in lines[1:]]
    csv_path.write_text("\n".join(old) + "\n")  # as a file of the earlier format
    rows = ex.run_grid(cells[:4], tmp_path, {"net": _replayed([])}, 0)
    assert csv_path.read_text().splitlines()[0] == ",".join(ex.FIELDS)
    assert [r["cell"] for r in rows] == [c.key for c in cells[:4]] and all(r["kind"] == "net" for r in rows)
    assert all(r["error_ss"] and r["c_bounded"] == "True" for r in rows)
    assert "replay" not in ex.summary_table(rows)
