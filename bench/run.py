"""Benchmarks of the compiled simulator against a per-step numpy baseline measured in the same run.

    .venv/bin/python bench/run.py            # full (about 3-4 min on 2 cores)
    .venv/bin/python bench/run.py --quick    # smoke version (short horizons, 100-follower graph)
    .venv/bin/python bench/run.py --json out.json [--strict]

Each case runs in its own subprocess (`bench/cases.py CASE`) so its peak RSS is its own. The
"ratio" column is the baseline's wall time per follower-step (numpy RK4 loop, bench/baseline_numpy.py)
divided by the case's wall time per follower-step. Exit status: 1 if a case failed; with --strict
also 1 if a target (issue acceptance) was missed.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import platform
import subprocess
import sys
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
GIB = 1024.0  # MiB


def provenance() -> str:
    """Commit, whether tvf_mesh/ has uncommitted edits, and a hash of the files measured."""
    import hashlib

    root = HERE.parent

    def git(*args: str) -> str:
        p = subprocess.run(["git", *args], cwd=root, capture_output=True, text=True, check=False)
        return p.stdout.strip() if p.returncode == 0 else "?"

    files = ("tvf_mesh/sim/simulator.py", "tvf_mesh/model/scenario.py", "tvf_mesh/protocols/core.py")
    h = hashlib.sha256()
    for f in files:
        h.update((root / f).read_bytes())
    dirty = git("status", "--porcelain", "--", "tvf_mesh")
    return (
        f"commit {git('rev-parse', '--short', 'HEAD')}{' + uncommitted edits' if dirty else ''}, "
        f"sha256(sim, scenario, core) {h.hexdigest()[:12]}"
    )


def run_case(case: str, quick: bool) -> dict[str, Any]:
    cmd = [sys.executable, str(HERE / "cases.py"), case] + (["--quick"] if quick else [])
    env = dict(os.environ, TVF_PROGRESS="0")
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=HERE.parent, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"case {case} failed (exit {proc.returncode}):\n{proc.stderr[-4000:]}")
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    if not lines:
        raise RuntimeError(f"case {case}: no JSON result on stdout:\n{proc.stdout[-2000:]}")
    out: dict[str, Any] = json.loads(lines[-1])
    return out


def _fmt_row(cells: list[str], widths: list[int]) -> str:
    return "  ".join(
        c.ljust(w) if k == 0 else c.rjust(w) for k, (c, w) in enumerate(zip(cells, widths, strict=True))
    )


def table(
    res: dict[str, dict[str, Any]], quick: bool
) -> tuple[list[list[str]], list[tuple[str, bool | None, str]]]:
    """Rows of the compact table and the target checks (name, ok, detail)."""
    b = res["baseline"]
    base = b["rk4"]["s_per_agent_step"]
    rows: list[list[str]] = []
    checks: list[tuple[str, bool | None, str]] = []

    def row(name: str, wall: float, sim_s: float, per_step: float, rss: float) -> None:
        rows.append([name, f"{wall:.3f}", f"{sim_s / wall:.2f}", f"{base / per_step:.1f}x", f"{rss:.0f} MiB"])

    n_b = b["agents"]
    for m, label in (("rk4", "numpy RK4"), ("euler", "numpy Euler")):
        r = b[m]
        row(
            f"baseline {label}, ex1 {b['sim_s']:g} s",
            r["wall_s"],
            b["sim_s"],
            r["s_per_agent_step"],
            b["rss_mib"],
        )
    steps_b = round(b["sim_s"] / b["dt"])
    row(
        f"compiled, ex1 {b['sim_s']:g} s",
        b["compiled"]["wall_s"],
        b["sim_s"],
        b["compiled"]["wall_s"] / (steps_b * n_b),
        b["rss_mib"],
    )

    e = res["example1"]
    e_step = e["wall_s"] / (e["steps"] * e["agents"])
    row(f"compiled, ex1 {e['sim_s']:g} s", e["wall_s"], e["sim_s"], e_step, e["rss_mib"])
    lg = res["large"]
    lb = lg["baseline_rk4"]
    rows.append(
        [
            f"baseline numpy RK4, N={lg['agents']} ({lb['steps']} steps)",
            f"{lb['wall_s']:.3f}",
            f"{lb['steps'] * lg['dt'] / lb['wall_s']:.4f}",
            f"{base / lb['s_per_agent_step']:.1f}x",
            "-",
        ]
    )
    l_step = lg["wall_s"] / (lg["steps"] * lg["agents"])
    row(f"compiled, N={lg['agents']} {lg['sim_s']:g} s", lg["wall_s"], lg["sim_s"], l_step, lg["rss_mib"])

    checks.append(
        (f"ex1 {e['sim_s']:g} s wall <= 1 s", None if quick else e["wall_s"] <= 1.0, f"{e['wall_s']:.3f} s")
    )
    checks.append(
        ("speed vs numpy RK4 baseline >= 10x (ex1)", base / e_step >= 10.0, f"{base / e_step:.1f}x")
    )
    checks.append(
        (
            "speed vs numpy Euler baseline >= 10x (ex1)",
            b["euler"]["s_per_agent_step"] / e_step >= 10.0,
            f"{b['euler']['s_per_agent_step'] / e_step:.1f}x",
        )
    )
    ref = b["compiled"]["err_window_max"]
    for m in ("rk4", "euler"):
        r = b[m]
        checks.append(
            (
                f"cross-validation ({m}): max err over last {b['window_s']:g} s of {b['sim_s']:g} s within 10 %",
                r["rel_diff_vs_compiled"] <= 0.10,
                f"baseline {r['err_window_max']:.5f} vs compiled {ref:.5f} ({100 * r['rel_diff_vs_compiled']:.2f} %)",
            )
        )
    checks.append(
        (
            f"N={lg['agents']} {lg['sim_s']:g} s wall <= 20 s",
            None if quick else lg["wall_s"] <= 20.0,
            f"{lg['wall_s']:.2f} s",
        )
    )
    checks.append((f"N={lg['agents']} peak RSS < 2 GiB", lg["rss_mib"] < 2 * GIB, f"{lg['rss_mib']:.0f} MiB"))
    return rows, checks


def split_lines(r: dict[str, Any]) -> list[str]:
    sp = r["split_s"]
    w = r["wall_s"]

    def pc(x: float) -> str:
        return f"{x:8.3f} s {100 * x / w:5.1f} %"

    out = [
        f"  shape.evaluate          {pc(sp['shape.evaluate'])}   (of which shape.base {sp['shape.base_only']:.3f} s)",
        f"  leader_input.evaluate   {pc(sp['leader_input.evaluate'])}",
        f"  _kernel ({sp['chunks']} chunks)     {pc(sp['_kernel'])}   "
        f"(core.tick_batch alone ~ {r['ticks_est_s']:.3f} s = {1e9 * r['tick_probe']['s_per_tick']:.0f} ns/tick)",
        f"  metrics                 {pc(sp['metrics'])}",
        f"  other (setup, buffers)  {pc(sp['other'])}",
    ]
    if sp.get("overlap", 0.0) > 0.0:
        out.append(
            f"  (pieces overlap by {sp['overlap']:.3f} s: inputs evaluated concurrently with the kernel)"
        )
    g = sp.get("shape.gather_alternative")
    if isinstance(g, float) and g == g:  # not NaN
        out.append(
            f"  (h by index gather instead of Shape.evaluate's mixing product: {g:.3f} s on the same grids)"
        )
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="short smoke version (used by a test)")
    ap.add_argument("--json", type=Path, help="write all raw results here")
    ap.add_argument("--strict", action="store_true", help="exit 1 when a target is missed")
    a = ap.parse_args()
    res: dict[str, dict[str, Any]] = {}
    prov = provenance()
    for case in ("baseline", "example1", "large"):
        print(f"[bench] running {case}{' (quick)' if a.quick else ''} ...", file=sys.stderr, flush=True)
        try:
            res[case] = run_case(case, a.quick)
        except RuntimeError as exc:
            print(f"[bench] {exc}", file=sys.stderr)
            return 1
    rows, checks = table(res, a.quick)
    header = ["case", "wall s", "sim-s/wall-s", "ratio", "peak RSS"]
    widths = [max(len(r[k]) for r in [header, *rows]) for k in range(len(header))]
    print(
        f"tvf_mesh benchmarks {'(quick) ' if a.quick else ''}{_dt.datetime.now().isoformat(timespec='seconds')}"
        f"  {platform.python_version()}  cpus={os.cpu_count()}"
    )
    print(f"measured: {prov}")
    print(f"example 1 from: {res['example1']['source']}")
    print(_fmt_row(header, widths))
    print(_fmt_row(["-" * w for w in widths], widths))
    for cells in rows:
        print(_fmt_row(cells, widths))
    print("ratio = (numpy RK4 baseline s per follower-step on ex1) / (row's s per follower-step)")
    for key in ("example1", "large"):
        r = res[key]
        print(f"\nsplit, {key} ({r['agents']} followers, {r['sim_s']:g} s, wall {r['wall_s']:.3f} s):")
        for ln in split_lines(r):
            print(ln)
    b = res["baseline"]
    print(f"\ncross-validation, ex1 {b['sim_s']:g} s, max tracking error over the last {b['window_s']:g} s:")
    print(f"  compiled {b['compiled']['err_window_max']:.5f}")
    for m in ("rk4", "euler"):
        r = b[m]
        print(
            f"  numpy {m:5s} {r['err_window_max']:.5f}  (rel diff {100 * r['rel_diff_vs_compiled']:.2f} %, "
            f"max |err diff| over the run {r['max_abs_err_diff_whole_run']:.2e}, "
            f"max |c diff| at end {r['c_final_max_abs_diff']:.2e})"
        )
    print("\ntargets:")
    ok_all = True
    for name, ok, detail in checks:
        ok_all = ok_all and ok is not False
        tag = "n/a " if ok is None else ("PASS" if ok else "MISS")
        print(
            f"  [{tag}] {name}: {detail}{' (quick run: wall targets are for the full run)' if ok is None else ''}"
        )
    if a.json:
        a.json.write_text(json.dumps({"provenance": prov, **res}, indent=1, default=float))
    return 1 if (a.strict and not ok_all) else 0


if __name__ == "__main__":
    sys.exit(main())
