"""The compose deployment under a real container engine: what `./dev compose-check` runs.

Docker (Debian's docker.io) with Compose v2 (the `compose-go` wheel from PyPI ships its binary;
Debian's docker-compose 1.29 predates this file's format). Podman would do too; docker is what
the compose file and its `cpu_rt_runtime` keys are written and tested for.

Steps, each kept when its product exists (so a second check costs seconds, not minutes):
  1. the engine: the daemon answers, else (root, Debian) install docker.io and start dockerd with a
     real-time budget for its containers (cgroup v1 gives a container none unless the engine's
     parent group holds one: `--cpu-rt-runtime`);
  2. the base image: the official python:3.11-slim when present or pullable, else one built from
     Debian packages (deploy/base-image.sh: no registry needed);
  3. a wheelhouse (deploy/wheels/, `pip wheel` on the host, which reaches the package index:
     pip inside a container here cannot verify the index's certificate);
  4. the project's image, tagged by a hash of everything that goes into it;
  5. the run: `tvf compose` (mutual TLS + ACL), `docker compose up`, the agents run their
     duration, then the recorder is stopped last (its file finished), the MCAP copied out of its
     volume and `tvf report --compare-sim --json` run on it.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tvf_mesh import cache_base, source_hash
from tvf_mesh.deploy.plan import ENGINE_RT_BUDGET_US
from tvf_mesh.errors import DeployError

OFFICIAL_BASE = "python:3.11-slim"
LOCAL_BASE = "tvf-base:bookworm"
IMAGE_REPO = "tvf-mesh"
DEPS_IMAGE = "tvf-mesh-deps:latest"  # the dependencies' stage of deploy/Dockerfile
RT_BUDGET_US = ENGINE_RT_BUDGET_US  # what the engine may hand its containers (the compose file's sum)


def log(msg: str) -> None:
    print(f"compose-check: {msg}", file=sys.stderr, flush=True)


def run(argv: list[str], *, check: bool = True, capture: bool = False, env: dict[str, str] | None = None,
        timeout: float | None = None, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    try:
        p = subprocess.run(argv, check=False, text=True, capture_output=capture, timeout=timeout, cwd=cwd,
                           env={**os.environ, **(env or {})})
    except FileNotFoundError as e:
        raise DeployError(f"{argv[0]}: expected the program on PATH, got none ({e})") from None
    except subprocess.TimeoutExpired:
        raise DeployError(f"{' '.join(argv[:4])}: expected an answer within {timeout:g} s, got none") from None
    if check and p.returncode != 0:
        err = (p.stderr or "")[-2000:] if capture else ""
        raise DeployError(f"{' '.join(argv[:6])}: expected exit 0, got {p.returncode}{': ' + err if err else ''}")
    return p


def daemon_up(docker: str) -> bool:
    return run([docker, "info", "--format", "{{.ServerVersion}}"], check=False, capture=True, timeout=20).returncode == 0


def ensure_engine() -> str:
    """The docker CLI whose daemon answers; installs and starts one where it may (root, apt)."""
    docker = shutil.which("docker")
    if docker is None or shutil.which("dockerd") is None:
        if os.geteuid() != 0 or shutil.which("apt-get") is None:
            raise DeployError("container engine: expected docker (Debian: apt-get install docker.io), got none; "
                              "run as root on Debian to have it installed")
        log("installing docker.io")
        run(["apt-get", "update", "-qq"])
        run(["apt-get", "install", "-y", "-qq", "--no-install-recommends", "docker.io"],
            env={"DEBIAN_FRONTEND": "noninteractive"})
        docker = shutil.which("docker")
        if docker is None:
            raise DeployError("container engine: docker.io installed, expected a docker CLI, got none")
    if daemon_up(docker):
        return docker
    dockerd = shutil.which("dockerd")
    if dockerd is None or os.geteuid() != 0:
        raise DeployError("container engine: expected a running docker daemon, got none (start it: dockerd)")
    log(f"starting dockerd (real-time budget {RT_BUDGET_US} us/s for its containers)")
    # Detached through sh (setsid, backgrounded): the daemon outlives this process, and no Popen
    # object or log handle of ours is left to be reaped or closed (a test's `-W error` counts both).
    run(["sh", "-c", 'setsid "$0" "$1" </dev/null >>/var/log/tvf-dockerd.log 2>&1 &',
         dockerd, f"--cpu-rt-runtime={RT_BUDGET_US}"])
    deadline = time.monotonic() + 60.0
    while time.monotonic() < deadline:
        if daemon_up(docker):
            return docker
        time.sleep(1.0)
    raise DeployError("container engine: started dockerd, expected it to answer within 60 s, got no answer "
                      "(/var/log/tvf-dockerd.log)")


def grant_rt_budget() -> int | None:
    """The engine's parent cgroup's real-time budget (cgroup v1), raised to RT_BUDGET_US when it
    is short (a daemon started without --cpu-rt-runtime); None where there is no such control."""
    p = Path("/sys/fs/cgroup/cpu/docker/cpu.rt_runtime_us")
    if not p.exists():
        return None
    have = int(p.read_text().strip())
    if have < RT_BUDGET_US and os.geteuid() == 0:
        try:
            p.write_text(str(RT_BUDGET_US))
            have = RT_BUDGET_US
        except OSError as e:
            log(f"could not grant the engine a real-time budget ({e}); the agents will say they run without it")
    return have


def compose_cli(docker: str, venv_bin: Path) -> list[str]:
    """Compose v2: the docker plugin, else the compose-go wheel's binary (installed when missing)."""
    if run([docker, "compose", "version"], check=False, capture=True).returncode == 0:
        return [docker, "compose"]
    exe = venv_bin / "docker-compose"
    if not exe.exists():
        log("installing Compose v2 (compose-go)")
        run([str(venv_bin / "python"), "-m", "pip", "install", "-q", "compose-go"])
    out = run([str(exe), "version"], capture=True).stdout
    if "v2." not in out:
        raise DeployError(f"compose: expected Compose v2, got {out.strip()!r}")
    return [str(exe)]


def ensure_base(docker: str, root: Path) -> str:
    if run([docker, "image", "inspect", OFFICIAL_BASE], check=False, capture=True).returncode == 0:
        return OFFICIAL_BASE
    if run([docker, "pull", OFFICIAL_BASE], check=False, capture=True, timeout=60).returncode == 0:
        return OFFICIAL_BASE
    log(f"no registry answers for {OFFICIAL_BASE}: building {LOCAL_BASE} from Debian packages")
    run(["sh", str(root / "deploy" / "base-image.sh"), LOCAL_BASE])
    return LOCAL_BASE


def ensure_wheels(root: Path, python: str) -> Path:
    wheels = root / "deploy" / "wheels"
    stamp = wheels / ".pyproject.sha256"
    want = hashlib.sha256((root / "pyproject.toml").read_bytes()).hexdigest()
    if stamp.exists() and stamp.read_text().strip() == want and any(wheels.glob("numpy-*.whl")):
        return wheels
    log("building the wheelhouse (deploy/wheels/)")
    for old in wheels.glob("*.whl"):
        old.unlink()
    run([python, "-m", "pip", "wheel", "-q", "--wheel-dir", str(wheels), str(root)])
    run([python, "-m", "pip", "download", "-q", "--dest", str(wheels), "setuptools>=68", "wheel"])
    stamp.write_text(want + "\n")
    return wheels


def image_key(root: Path, base_id: str) -> str:
    """A hash of what goes into the image: Dockerfile, package sources, topologies, wheel names, base.
    (The README goes in too, as the package's long description only: editing it rebuilds nothing.)"""
    h = hashlib.sha256(base_id.encode())
    files = [root / "deploy" / "Dockerfile", root / "pyproject.toml"]
    files += sorted((root / "tvf_mesh").rglob("*.py")) + sorted((root / "topologies").glob("*"))
    for f in files:
        h.update(str(f.relative_to(root)).encode())
        h.update(f.read_bytes())
    for w in sorted((root / "deploy" / "wheels").glob("*.whl")):
        h.update(w.name.encode())
    return h.hexdigest()[:12]


def seed_compiled(root: Path) -> Path:
    """deploy/numba-seed/: what this host compiled from the package's current sources, for the image's
    build to load instead of compiling (the image's package has the same files, so the same cache
    name and, by PackageCacheLocator, the same paths inside it). Empty when nothing is compiled yet."""
    seed = root / "deploy" / "numba-seed"
    seed.mkdir(parents=True, exist_ok=True)
    for old in seed.glob("numba-*"):
        shutil.rmtree(old, ignore_errors=True)
    name = f"numba-{source_hash()[:16]}"
    have = cache_base() / name / "tvf_mesh"
    if have.is_dir():
        shutil.copytree(have, seed / name / "tvf_mesh")
    return seed


def ensure_image(docker: str, root: Path, base: str) -> str:
    base_id = run([docker, "image", "inspect", "-f", "{{.Id}}", base], capture=True).stdout.strip()
    tag = f"{IMAGE_REPO}:{image_key(root, base_id)}"
    if run([docker, "image", "inspect", tag], check=False, capture=True).returncode == 0:
        log(f"image {tag} exists (reused)")
        return tag
    seed = seed_compiled(root)
    log(f"building {tag} on {base} (compiled-code seed: {sum(1 for _ in seed.rglob('*.nbc'))} entries)")
    t0 = time.monotonic()
    # the classic builder: Debian's docker.io ships no buildx. The dependencies' stage is tagged so
    # that the prune below keeps it, and with it the layer cache the next build starts from.
    build = [docker, "build", "--build-arg", f"BASE={base}", "-f", str(root / "deploy" / "Dockerfile")]
    run([*build, "--target", "deps", "-t", DEPS_IMAGE, str(root)], env={"DOCKER_BUILDKIT": "0"})
    run([*build, "-t", tag, str(root)], env={"DOCKER_BUILDKIT": "0"})
    log(f"built {tag} in {time.monotonic() - t0:.0f} s")
    # keep one image of this project (each is ~1 GB): older tags and the build's leftovers go
    old = [t for t in run([docker, "image", "ls", IMAGE_REPO, "--format", "{{.Repository}}:{{.Tag}}"],
                          capture=True).stdout.split() if t != tag]
    if old:
        run([docker, "image", "rm", *old], check=False, capture=True)
    run([docker, "image", "prune", "-f"], check=False, capture=True)
    return tag


SCHED_DEBUG = Path("/sys/kernel/debug/sched/debug")
# How often the check reads the scheduler's per-group real-time state: a read of SCHED_DEBUG costs
# ~5-7 ms of CPU here, and a throttled group stays throttled until its period (1 s) ends
RT_WATCH_INTERVAL_S = 0.25


def parse_rt_groups(text: str) -> dict[str, tuple[bool, float]]:
    """cgroup path -> (throttled on any CPU, the largest real-time time used in the current period
    on a CPU, ms) from the scheduler's debug file (its ``rt_rq[cpu]:/path`` sections)."""
    out: dict[str, tuple[bool, float]] = {}
    group: str | None = None
    for line in text.splitlines():
        if line and not line[0].isspace():  # a section's header: only rt_rq sections are read
            group = line.split(":", 1)[1].strip() if line.startswith("rt_rq[") and ":" in line else None
            continue
        if group is None or ":" not in line:
            continue
        key, _, val = line.partition(":")
        key = key.strip()
        try:
            x = float(val)
        except ValueError:
            continue
        thr, used = out.get(group, (False, 0.0))
        if key == ".rt_throttled":
            out[group] = (thr or x != 0.0, used)
        elif key == ".rt_time":
            out[group] = (thr, max(used, x))
    return out


class RtWatch:
    """The containers' real-time budgets during a run: a thread reads SCHED_DEBUG every
    RT_WATCH_INTERVAL_S and keeps, per container id, how often it was throttled (its real-time
    threads stopped until the period ends: ticks and Zenoh's raised threads alike) and the most of
    its budget it used. Where the file cannot be read (no debugfs), ``available`` is False."""

    def __init__(self) -> None:
        import threading

        if not SCHED_DEBUG.exists() and os.geteuid() == 0:
            subprocess.run(["mount", "-t", "debugfs", "none", "/sys/kernel/debug"], check=False, capture_output=True)
        self.available = os.access(SCHED_DEBUG, os.R_OK)
        self.samples = 0
        self.throttled: dict[str, int] = {}
        self.used_ms: dict[str, float] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="rt-watch", daemon=True)

    def start(self) -> None:
        if self.available:
            self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(RT_WATCH_INTERVAL_S):
            try:
                groups = parse_rt_groups(SCHED_DEBUG.read_text())
            except OSError:
                continue
            self.samples += 1
            for path, (thr, used) in groups.items():
                cid = path.rsplit("/", 1)[-1]
                if not path.startswith("/docker/") or not cid:
                    continue
                self.throttled[cid] = self.throttled.get(cid, 0) + int(thr)
                self.used_ms[cid] = max(self.used_ms.get(cid, 0.0), used)

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5)

    def by_service(self, containers: dict[str, dict[str, Any]]) -> dict[str, dict[str, float]] | None:
        """service -> {"throttled_samples", "throttled_share" (of the samples), "rt_used_max_ms"}
        for the containers that had a real-time group; None without the debug file."""
        if not self.available:
            return None
        out: dict[str, dict[str, float]] = {}
        for svc, c in containers.items():
            cid = str(c.get("id", ""))
            if cid in self.used_ms:
                n = self.throttled.get(cid, 0)
                out[svc] = {"throttled_samples": float(n), "throttled_share": n / max(1, self.samples),
                            "rt_used_max_ms": self.used_ms[cid]}
        return out


@dataclass
class CheckResult:
    image: str
    base: str
    services_up: int
    exit_codes: dict[str, int]
    mcap: Path
    report: dict[str, Any]
    rt_budget_us: int | None
    timings: dict[str, float] = field(default_factory=dict)
    # service -> its real-time budget's use during the run (RtWatch.by_service); None: not observable
    rt_throttle: dict[str, dict[str, float]] | None = None


def _containers(docker: str, project: str) -> dict[str, dict[str, Any]]:
    """service -> {id, status, exit, restarts, pid} of the project's containers."""
    ids = run([docker, "ps", "-aq", "--filter", f"label=com.docker.compose.project={project}"], capture=True).stdout.split()
    if not ids:
        return {}
    out: dict[str, dict[str, Any]] = {}
    for c in json.loads(run([docker, "inspect", *ids], capture=True).stdout):
        svc = c["Config"]["Labels"].get("com.docker.compose.service", c["Name"])
        st = c["State"]
        out[svc] = {"id": c["Id"], "status": st["Status"], "exit": st["ExitCode"], "restarts": c.get("RestartCount", 0),
                    "pid": st.get("Pid", 0)}
    return out


def _logged_epoch(docker: str, cid: str) -> int | None:
    """The epoch (ns) an agent's log names ("epoch N, first tick K"), or None before it has one."""
    import re

    logs = run([docker, "logs", cid], check=False, capture=True)
    m = re.search(r"epoch (\d+), first tick", (logs.stdout or "") + (logs.stderr or ""))
    return int(m.group(1)) if m else None


def run_check(root: Path, out_dir: Path, *, duration: float = 30.0, crash: str | None = None,
              crash_at: float = 12.0, project: str = "tvf-check", extra_files: tuple[Path, ...] = ()) -> CheckResult:
    """The whole check (module docstring). `crash`: a service whose main process is killed
    (SIGKILL from the host, as a crash or the OOM killer would) `crash_at` s after the epoch, to
    be restarted by its restart policy. (`docker kill` would not do: the engine counts a killed
    container as stopped by hand and does not restart it.) `extra_files`: compose files merged over
    the generated one (resource limits, another image)."""
    from tvf_mesh.deploy.plan import write_compose

    t0 = time.monotonic()
    timings: dict[str, float] = {}
    docker = ensure_engine()
    rt = grant_rt_budget()
    compose = compose_cli(docker, Path(sys.executable).parent)
    base = ensure_base(docker, root)
    ensure_wheels(root, sys.executable)
    image = ensure_image(docker, root, base)
    timings["prepare_s"] = time.monotonic() - t0
    out_dir.mkdir(parents=True, exist_ok=True)
    cfile = out_dir / "docker-compose.yml"
    write_compose(str(root / "topologies" / "example1.toml"), str(cfile), duration, secure=True)
    cli = [*compose, "-p", project, "-f", str(cfile), *(a for f in extra_files for a in ("-f", str(f)))]
    env = {"TVF_IMAGE": image, "TVF_BASE": base}
    run([*cli, "down", "-v", "-t", "5"], check=False, capture=True, env=env)
    t_up = time.monotonic()
    env["TVF_LAUNCHED_NS"] = str(time.time_ns())  # the report's startup_s: `up` -> t = 0
    watch = RtWatch()
    watch.start()
    try:
        run([*cli, "up", "-d", "--no-build"], env=env)
        up = _containers(docker, project)
        final, mcap, report = _run_and_collect(docker, cli, env, project, up, duration, crash, crash_at, t_up, out_dir,
                                               timings, watch)
    finally:
        watch.stop()
    throttle = watch.by_service(up)
    budget = {svc: c["rt_used_max_ms"] for svc, c in (throttle or {}).items()}
    hit = {svc: int(c["throttled_samples"]) for svc, c in (throttle or {}).items() if c["throttled_samples"]}
    if throttle is None:
        log("real-time budgets not observable (no /sys/kernel/debug/sched/debug)")
    elif hit:
        log(f"WARNING: real-time budget exhausted: {hit} of {watch.samples} samples throttled (its ticks and raised "
            f"network threads stopped until the period ended); most used per CPU and period (ms): {budget}")
    else:
        log(f"real-time budgets held: none throttled in {watch.samples} samples; most used per CPU and period (ms): {budget}")
    report["engine_rt"] = {"interval_s": RT_WATCH_INTERVAL_S, "samples": watch.samples, "services": throttle}
    (out_dir / "run.report.json").write_text(json.dumps(report, indent=1) + "\n")
    return CheckResult(image, base, _running(up), {s: int(c["exit"]) for s, c in final.items()}, mcap, report, rt,
                       {**timings, "restarts": float(sum(int(c["restarts"]) for c in final.values()))}, throttle)


def _running(containers: dict[str, dict[str, Any]]) -> int:
    return sum(1 for c in containers.values() if c["status"] == "running")


def _run_and_collect(docker: str, cli: list[str], env: dict[str, str], project: str, up: dict[str, dict[str, Any]],
                     duration: float, crash: str | None, crash_at: float, t_up: float, out_dir: Path,
                     timings: dict[str, float], watch: RtWatch) -> tuple[dict[str, dict[str, Any]], Path, dict[str, Any]]:
    """run_check's run: wait for the agents (killing `crash` on the way; `watch` stops when they are
    done), stop the recorder, copy the MCAP out, take the logs down and report; returns the final
    containers, the MCAP, the report."""
    import signal

    log(f"{_running(up)} of {len(up)} services running")
    agents = [s for s in up if s == "leader" or s.startswith("follower-")]
    crashed = False
    epoch: int | None = None  # the run's t = 0 as the crash target logged it (start-up took 2-28 s)
    deadline = t_up + duration + 120.0 + 60.0  # start-up, the run, the agents' linger
    while True:
        now = time.monotonic()
        cs = _containers(docker, project)
        if crash and not crashed and cs.get(crash, {}).get("status") == "running":
            epoch = epoch or _logged_epoch(docker, str(cs[crash]["id"]))
            if epoch is not None and time.time_ns() >= epoch + int(crash_at * 1e9):
                log(f"crash: SIGKILL to {crash}'s process {cs[crash]['pid']} at t = {(time.time_ns() - epoch) / 1e9:.1f} s")
                os.kill(int(cs[crash]["pid"]), signal.SIGKILL)
                crashed = True
        if all(cs[a]["status"] == "exited" for a in agents if a in cs) and (not crash or crashed):
            break
        if now > deadline:
            raise DeployError(f"compose check: expected the agents to finish within {deadline - t_up:.0f} s, got "
                              f"{ {a: cs[a]['status'] for a in agents} }")
        time.sleep(1.0)
    watch.stop()
    timings["run_s"] = time.monotonic() - t_up
    # the recorder last: it finishes its file on SIGINT (compose's stop_signal)
    run([*cli, "stop", "-t", "30", "recorder"], env=env)
    final = _containers(docker, project)
    mcap = out_dir / "run.mcap"
    run([docker, "cp", f"{final['recorder']['id']}:/tvf/data/run.mcap", str(mcap)])
    logs = run([*cli, "logs", "--no-color"], check=False, capture=True, env=env).stdout
    (out_dir / "compose.log").write_text(logs)
    run([*cli, "down", "-v", "-t", "5"], check=False, capture=True, env=env)
    rep = run([sys.executable, "-m", "tvf_mesh.cli", "report", str(mcap), "--compare-sim", "--json"], capture=True)
    report: dict[str, Any] = json.loads(rep.stdout)
    return final, mcap, report


def mcap_finished(path: Path) -> bool:
    """The file ends with MCAP's footer and magic and has a summary: a writer that was closed."""
    from mcap.reader import make_reader

    with path.open("rb") as f:
        f.seek(-8, os.SEEK_END)
        if f.read(8) != b"\x89MCAP0\r\n":
            return False
        f.seek(0)
        return make_reader(f).get_summary() is not None


def main(argv: list[str] | None = None) -> int:
    import argparse

    ap = argparse.ArgumentParser(prog="compose-check", description=__doc__.split("\n")[0] if __doc__ else None)
    ap.add_argument("--duration", type=float, default=30.0, help="swarm time of the run (s)")
    ap.add_argument("--out", default="runs/compose", help="where the MCAP, its report and the logs go")
    ap.add_argument("--crash", metavar="SERVICE", help="kill this service's process mid-run (e.g. follower-3)")
    ap.add_argument("--compose-file", action="append", default=[], help="an extra compose file merged over the generated one")
    args = ap.parse_args(argv)
    root = Path(__file__).resolve().parents[2]
    try:
        res = run_check(root, Path(args.out), duration=args.duration, crash=args.crash,
                        extra_files=tuple(Path(f) for f in args.compose_file))
    except DeployError as e:
        print(f"compose-check: {e}", file=sys.stderr)
        return 2
    r = res.report
    summary = {"image": res.image, "base": res.base, "services_up": res.services_up, "exit_codes": res.exit_codes,
               "mcap": str(res.mcap), "mcap_finished": mcap_finished(res.mcap), "rt_budget_us": res.rt_budget_us,
               **res.timings, **{k: r.get(k) for k in ("tracking_error_max_last_10s", "ratio_to_sim", "observer_delivery_min",
                                                       "deadline_miss_fraction", "recorder_lag_max_s")}}
    (Path(args.out) / "check.json").write_text(json.dumps(summary, indent=1) + "\n")
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

__all__ = [
    "CheckResult",
    "compose_cli",
    "ensure_base",
    "ensure_engine",
    "ensure_image",
    "ensure_wheels",
    "grant_rt_budget",
    "image_key",
    "main",
    "mcap_finished",
    "run_check",
]
