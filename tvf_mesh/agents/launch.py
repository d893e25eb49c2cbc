"""Process entry points (`tvf agent|leader|record|router|swarm`) and the local multi-process launcher.

The launcher designs the gains once (or reads them from the design cache) and hands every process
the same gains file (each agent could design its own from its dynamics alone: the design never uses
the graph), warms the compiled protocol cache, then starts the recorder, the followers and the
leader as separate OS processes, each with its own Zenoh session. They are forked from the
launcher (a zygote: imports, scenario, gains and compiled protocol are already in memory; 8 fresh
interpreters cost 8 x ~4 s of CPU on 2 cores) with the argv a `python -m tvf_mesh.cli` child would
have, so ps, pgrep -f and /proc/<pid>/cmdline show the same processes as before. The leader
awaits every member's liveliness token before it fixes the epoch. When the agents have finished
their duration the launcher stops the recorder with SIGINT; SIGINT/SIGTERM to the launcher are
forwarded to every child, which all finish cleanly.
"""

from __future__ import annotations

import asyncio
import contextlib
import ctypes
import gc
import importlib
import io
import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import time
import traceback
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, NoReturn

from tvf_mesh.agents.runtime import RunSettings, check_settings, members_of
from tvf_mesh.errors import AgentError, RecordingError
from tvf_mesh.model.design import Gains, design_cached, gains_from_json, gains_to_json
from tvf_mesh.model.local import local_view
from tvf_mesh.model.scenario import Scenario
from tvf_mesh.model.topology import load_scenario
from tvf_mesh.net.router import setup_logging
from tvf_mesh.net.sched import spread_cpus
from tvf_mesh.runfile.recording import clear_run

log = logging.getLogger(__name__)


def load_gains(scenario: Scenario, gains_path: str | None) -> Gains:
    if gains_path is None:
        return design_cached(scenario)
    p = Path(gains_path)
    try:
        data = json.loads(p.read_text())
    except (OSError, ValueError) as e:
        raise AgentError(f"--gains {p}: expected a readable JSON gains file (tvf design --json), got: {e}") from e
    return gains_from_json(data.get("gains", data) if isinstance(data, dict) else data, f"--gains {p}")


def cmd_agent(path: str, agent_id: int, gains_path: str | None, settings: RunSettings) -> int:
    """A follower (or the leader, when agent_id is the leader's id) as this process."""
    from tvf_mesh.agents.runtime import run_agent

    check_settings(settings)
    sc = load_scenario(path)
    view = local_view(sc, load_gains(sc, gains_path), agent_id)
    setup_logging(name=f"{view.role}-{agent_id}")
    return asyncio.run(run_agent(view, settings))


def cmd_agents(path: str, ids: list[int], gains_path: str | None, settings: RunSettings) -> int:
    """Several followers in this process (`tvf agents FILE --ids 1,2,3`), one shared session."""
    from tvf_mesh.agents.runtime import run_agents

    check_settings(settings)
    sc = load_scenario(path)
    gains = load_gains(sc, gains_path)
    views = [local_view(sc, gains, i) for i in ids]
    setup_logging(name=f"agents-{ids[0]}..{ids[-1]}")
    return asyncio.run(run_agents(views, settings))


def cmd_leader(path: str, gains_path: str | None, settings: RunSettings) -> int:
    sc = load_scenario(path)
    if sc.graph.leader is None:
        raise AgentError(f"{path}: [agents] leader: expected a leader id for `tvf leader`, got none")
    return cmd_agent(path, sc.graph.leader, gains_path, settings)


def cmd_record(
    path: str, out: str, gains_path: str | None, settings: RunSettings, impairment_json: str | None = None,
    launched_ns: int | None = None,
) -> int:
    from tvf_mesh.agents.recorder import run_recorder

    sc = load_scenario(path)
    gains = load_gains(sc, gains_path)
    impairment: dict[str, Any] | None = None
    if impairment_json:
        try:
            impairment = json.loads(Path(impairment_json).read_text())
        except (OSError, ValueError) as e:
            raise RecordingError(f"--impairment-json {impairment_json}: expected a readable JSON object, got: {e}") from e
        if not isinstance(impairment, dict):
            raise RecordingError(f"--impairment-json {impairment_json}: expected a JSON object, got "
                                 f"{type(impairment).__name__}")
    setup_logging(name="recorder")
    try:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise RecordingError(f"cannot write run file {out}: cannot create its folder: {e.strerror or e}") from e
    return asyncio.run(run_recorder(sc, gains, out, settings, impairment, launched_ns=launched_ns))


def warm_compiled(scenario: Scenario, gains: Gains, settings: RunSettings) -> None:
    """Compile (or load from the on-disk cache) the protocol step once, before N processes race to."""

    from tvf_mesh.agents.step import FollowerStep

    views = [local_view(scenario, gains, f) for f in scenario.graph.followers]
    # one that hears the leader compiles the lost-leader prediction as well
    view = next((v for v in views if any(e.leader for e in v.in_edges)), views[0])
    step = FollowerStep(view, settings.variant, 1.0 / settings.rate, settings.compensation, settings.stale,
                        adaptation=settings.adaptation_mode(), adaptation_tau=settings.adaptation_tau())
    step.warm()


# ---- the zygote: `tvf swarm` forks its children ------------------------------------------------
#
# Measured (Example 1, warm caches): exec'd children each paid ~2.5 s of imports, 0.3-1 s loading the
# topology and 1-2.5 s loading the compiled protocol from numba's cache; 8 of them on 2 cores put t = 0
# ~18-20 s after the command. Forked, they start with all of that in memory.
#
# Forking is safe only while the launcher has one thread and no Zenoh session: run_swarm opens none,
# `import zenoh` starts no thread (its runtime starts with the first session), numba compiles and
# loads in the calling thread, and OpenBLAS runs single-threaded (OPENBLAS_NUM_THREADS=1, set by
# tvf_mesh/__init__). /proc/self/task of the launcher at the fork holds its main thread only;
# fork_child checks that and logs otherwise.

_PR_SET_NAME = 15
_PR_SET_MM = 35
_PR_SET_MM_MAP = 14
_TITLE: list[ctypes.Array[ctypes.c_char]] = []  # the child's argv bytes: the kernel points at them


class _MmMap(ctypes.Structure):
    """struct prctl_mm_map (linux/prctl.h)."""

    _fields_ = (
        ("start_code", ctypes.c_uint64), ("end_code", ctypes.c_uint64), ("start_data", ctypes.c_uint64),
        ("end_data", ctypes.c_uint64), ("start_brk", ctypes.c_uint64), ("brk", ctypes.c_uint64),
        ("start_stack", ctypes.c_uint64), ("arg_start", ctypes.c_uint64), ("arg_end", ctypes.c_uint64),
        ("env_start", ctypes.c_uint64), ("env_end", ctypes.c_uint64), ("auxv", ctypes.c_void_p),
        ("auxv_size", ctypes.c_uint32), ("exe_fd", ctypes.c_uint32),
    )


def set_process_title(argv: list[str]) -> None:
    """/proc/self/cmdline := argv (NUL-separated, exactly as exec'd with it), comm := argv[0]'s name.

    The launcher's own argv area is too small for a child's argv, and writing past it into the
    environment makes the kernel show one space-joined string (what setproctitle does). prctl
    PR_SET_MM_MAP points the kernel's arg_start/arg_end at a buffer of our own instead; it needs no
    capability when the exe link is left alone (CAP_SYS_RESOURCE, which PR_SET_MM_ARG_START needs,
    is missing in containers). Where it is refused (a kernel without CONFIG_CHECKPOINT_RESTORE, a
    seccomp filter), setproctitle: ps and pgrep -f then still show the same command line."""
    libc = ctypes.CDLL(None, use_errno=True)
    name = os.path.basename(argv[0]).encode()[:15]
    libc.prctl(_PR_SET_NAME, ctypes.c_char_p(name), 0, 0, 0)
    data = b"\0".join(a.encode() for a in argv) + b"\0"
    buf = ctypes.create_string_buffer(data, len(data))
    _TITLE[:] = [buf]
    try:
        st = [int(x) for x in Path("/proc/self/stat").read_text().rsplit(")", 1)[1].split()[1:]]
        f = {k: st[i - 4] for k, i in (("start_code", 26), ("end_code", 27), ("start_stack", 28), ("start_data", 45),
                                         ("end_data", 46), ("start_brk", 47), ("env_start", 50), ("env_end", 51))}
        libc.sbrk.restype = ctypes.c_void_p
        brk = libc.sbrk(0)
        addr = ctypes.addressof(buf)
        mm = _MmMap(**f, brk=brk or f["start_brk"], arg_start=addr, arg_end=addr + len(data), auxv=None, auxv_size=0,
                    exe_fd=0xFFFFFFFF)
        if libc.prctl(_PR_SET_MM, _PR_SET_MM_MAP, ctypes.byref(mm), ctypes.sizeof(mm), 0) == 0:
            return
        err = ctypes.get_errno()
    except (OSError, ValueError, IndexError) as e:
        err = getattr(e, "errno", 0) or 0
    import setproctitle  # one string, not an argv: b"agent" is no element of the cmdline then

    setproctitle.setproctitle(" ".join(argv))
    log.debug("process title by setproctitle (prctl PR_SET_MM_MAP: %s)", os.strerror(err) if err else "failed")


class ForkedProcess:
    """A Popen-like handle of a child forked by `fork_child`: pid, args, poll, wait, send_signal,
    terminate, kill, returncode (negative: the signal that ended it), as the launcher uses Popen."""

    def __init__(self, pid: int, args: list[str]) -> None:
        self.pid = pid
        self.args = args
        self.returncode: int | None = None

    def poll(self) -> int | None:
        if self.returncode is None:
            try:
                pid, status = os.waitpid(self.pid, os.WNOHANG)
            except ChildProcessError:  # reaped elsewhere: its status is lost (Popen says 0 too)
                self.returncode = 0
            else:
                if pid == self.pid:
                    self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        if timeout is None:
            while self.poll() is None:
                try:
                    _, status = os.waitpid(self.pid, 0)
                except ChildProcessError:
                    self.returncode = 0
                else:
                    self.returncode = os.waitstatus_to_exitcode(status)
        end = time.monotonic() + (timeout or 0.0)
        delay = 0.001
        while self.poll() is None:
            if time.monotonic() >= end:
                raise subprocess.TimeoutExpired(self.args, timeout or 0.0)
            time.sleep(delay)
            delay = min(2 * delay, 0.05)
        assert self.returncode is not None
        return self.returncode

    def send_signal(self, sig: int) -> None:
        if self.poll() is None:  # never signal a reaped pid: it may be someone else's by now
            os.kill(self.pid, sig)

    def terminate(self) -> None:
        self.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


_CLI = ["-m", "tvf_mesh.cli"]


def fork_child(argv: list[str], log_path: Path, append: bool = False) -> ForkedProcess:
    """Start `argv` (`python -m tvf_mesh.cli ARGS`) as a fork of this process running
    `tvf_mesh.cli.main(ARGS)`: its own session, stdout and stderr on log_path, default signal
    dispositions and mask, fresh logging, the same cmdline; it always ends in os._exit."""
    if argv[1:3] != _CLI:
        raise AgentError(f"fork_child: expected a `python -m tvf_mesh.cli ...` argv, got {argv[:3]}")
    threads = os.listdir("/proc/self/task")
    if len(threads) > 1:  # a fork keeps only the calling thread: locks the others held stay held
        log.warning("fork_child: the launcher runs %d threads (expected 1: %s); forking anyway", len(threads),
                    ", ".join(Path(f"/proc/self/task/{t}/comm").read_text().strip() for t in threads))
    fd = os.open(log_path, os.O_WRONLY | os.O_CREAT | (os.O_APPEND if append else os.O_TRUNC), 0o644)
    for stream in (sys.stdout, sys.stderr):  # else the child writes the launcher's buffered output again
        stream.flush()
    # SIGINT/SIGTERM held until the child has its own handlers: the launcher's forward() (which
    # signals the other children) must never run in a child
    mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
    try:
        pid = os.fork()
        if pid == 0:
            _child_main(argv, fd)
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)
        os.close(fd)
    return ForkedProcess(pid, argv)


def _child_main(argv: list[str], fd: int) -> NoReturn:
    code = 1
    try:
        os.setsid()  # like start_new_session: a terminal's ^C reaches the launcher only, which forwards it
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        # as Popen(close_fds=True): nothing the launcher inherited (a caller's pipe, flock's lock) stays
        # open in the child. The launcher itself holds no descriptor a Python object owns (checked:
        # /proc/<launcher>/fd at the forks is 0-2 plus what its caller passed down)
        os.closerange(3, os.sysconf("SC_OPEN_MAX"))
        for sig in signal.valid_signals():  # the dispositions a fresh interpreter starts with
            if sig in (signal.SIGKILL, signal.SIGSTOP):
                continue
            with contextlib.suppress(OSError, ValueError):
                signal.signal(sig, signal.SIG_IGN if sig in (signal.SIGPIPE, signal.SIGXFSZ) else signal.SIG_DFL)
        signal.signal(signal.SIGINT, signal.default_int_handler)
        signal.set_wakeup_fd(-1)
        signal.pthread_sigmask(signal.SIG_SETMASK, set())
        set_process_title(argv)
        # as PYTHONUNBUFFERED=1 had it: every line in the log at once, for failure_tails and the tests
        os.environ["PYTHONUNBUFFERED"] = "1"
        sys.stdout = io.TextIOWrapper(io.FileIO(1, "w", closefd=False), write_through=True, line_buffering=True)
        sys.stderr = io.TextIOWrapper(io.FileIO(2, "w", closefd=False), write_through=True, line_buffering=True,
                                      errors="backslashreplace")
        root = logging.getLogger()
        for h in list(root.handlers):  # setup_logging's basicConfig must configure this process
            root.removeHandler(h)
        gc.enable()
        # what `python -m MODULE ARGS` would run (the module named in argv: the CLI, above this layer)
        code = importlib.import_module(argv[2]).main(argv[3:])
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
        if not isinstance(e.code, int | None):
            print(e.code, file=sys.stderr)
    except KeyboardInterrupt:  # an interpreter dies of the SIGINT it did not handle: so does this child
        _flush()
        signal.signal(signal.SIGINT, signal.SIG_DFL)
        os.kill(os.getpid(), signal.SIGINT)
    except BaseException:
        traceback.print_exc()
        code = 1
    finally:
        _flush()
        os._exit(code & 0xFF)  # never the launcher's stack, atexit handlers or finally blocks


def _flush() -> None:
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(OSError, ValueError):
            stream.flush()


def command_time_ns() -> int:
    """Wall-clock ns at which this process started: when the user ran the command.

    /proc/self/stat starttime is in clock ticks since boot (CLOCK_BOOTTIME); /proc/stat's btime
    would date the boot to the whole second only, so the boot is dated as now minus CLOCK_BOOTTIME.
    Where that cannot be read (or makes no sense: in the future, or over an hour ago), now."""
    now = time.time_ns()
    try:
        ticks = int(Path("/proc/self/stat").read_text().rsplit(")", 1)[1].split()[19])
        t = now - time.clock_gettime_ns(time.CLOCK_BOOTTIME) + ticks * 10**9 // os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError, AttributeError):
        return now
    return t if now - 3600 * 10**9 < t <= now else now


@dataclass
class Child:
    name: str
    argv: list[str]
    log_path: Path
    proc: subprocess.Popen[bytes] | ForkedProcess | None = None
    started: float = 0.0
    code: int | None = None
    exits: list[int] = field(default_factory=list)  # exit codes of earlier processes (restarted)
    fork: bool = False  # forked from this process (tvf swarm) rather than exec'd (tvf lab: netns exec)

    def start(self, env: dict[str, str]) -> None:
        if self.fork:
            self.proc = fork_child(self.argv, self.log_path, append=bool(self.exits))
        else:
            fh = open(self.log_path, "ab" if self.exits else "wb")  # noqa: SIM115 - the child owns it
            self.proc = subprocess.Popen(self.argv, stdout=fh, stderr=subprocess.STDOUT, env=env,
                                         start_new_session=True)
            fh.close()
        self.started = time.monotonic()


@dataclass
class SwarmResult:
    out: Path
    run_dir: Path
    codes: dict[str, int | None]
    wall_s: float
    logs: dict[str, str] = field(default_factory=dict)
    interrupted: bool = False
    restarted: dict[str, list[int]] = field(default_factory=dict)  # name -> exit codes of the restarted

    def to_json(self) -> dict[str, Any]:
        return {"out": str(self.out), "run_dir": str(self.run_dir), "exit_codes": self.codes,
                "wall_s": self.wall_s, "logs": self.logs, "interrupted": self.interrupted,
                "restarted": self.restarted}


def impair_args(settings: RunSettings) -> list[str]:
    """CLI flags reproducing the settings' compensation and impairment (children, compose, lab)."""
    imp = settings.impairment
    out = ["--compensation", settings.compensation, "--stale", repr(settings.stale)]
    if settings.adaptation is not None:
        out += ["--adaptation", settings.adaptation]
    if settings.adaptation_delay is not None:
        out += ["--adaptation-delay", repr(settings.adaptation_delay)]
    for flag, val, dflt in (("--delay", imp.delay, 0.0), ("--jitter", imp.jitter, 0.0), ("--loss", imp.loss, 0.0),
                            ("--burst", imp.burst, 1.0), ("--reorder", imp.reorder, 0.0),
                            ("--reorder-delay", imp.reorder_delay, 0.01),
                            ("--exchange-period", imp.exchange_period, 0.0)):
        if val != dflt:
            out += [flag, repr(val)]
    for a, b in imp.links:
        out += ["--impair-link", f"{a}:{b}"]
    if imp.seed:
        out += ["--seed", str(imp.seed)]
    return out


def _tvf(*args: str) -> list[str]:
    return [sys.executable, "-m", "tvf_mesh.cli", *args]


def swarm_children(
    path: str, out: Path, gains_path: Path, settings: RunSettings, scenario: Scenario, log_dir: Path,
    rows: dict[int, str] | None = None, per_process: int = 1, skews: dict[int, float] | None = None,
) -> list[Child]:
    """The processes of a local swarm: recorder, followers, leader (in start order)."""
    common = ["--gains", str(gains_path), "--rate", repr(settings.rate), "--wait", repr(settings.wait),
              *settings.net.to_args(), *impair_args(settings)]
    if settings.variant:
        common += ["--variant", settings.variant]
    timed = common + (["--duration", repr(settings.duration)] if settings.duration is not None else [])
    timed += ["--telemetry-rate", repr(settings.telemetry_rate), "--realtime", settings.realtime]
    if settings.phase is not None:
        timed += ["--phase", repr(settings.phase)]
    if settings.net_priority != RunSettings.net_priority:
        timed += ["--net-priority", str(settings.net_priority)]
    if settings.state_dir:
        timed += ["--state-dir", settings.state_dir]
    if settings.leader_timeout != RunSettings.leader_timeout:
        timed += ["--leader-timeout", repr(settings.leader_timeout)]
    if settings.max_clock_offset != RunSettings.max_clock_offset:
        timed += ["--max-clock-offset", repr(settings.max_clock_offset)]

    def skew(i: int) -> list[str]:
        return ["--clock-offset", repr(skews[i])] if skews and i in skews else []

    live = ["--live", settings.live] if settings.live is not None else []
    kids = [Child("recorder", _tvf("record", path, "--out", str(out), *common, *live), log_dir / "recorder.log")]
    fol = list(scenario.graph.followers)
    if per_process <= 1:
        for i in fol:
            file = (rows or {}).get(i, path)
            kids.append(Child(f"follower-{i}", _tvf("agent", file, "--id", str(i), *timed, *skew(i)),
                              log_dir / f"follower-{i}.log"))
    else:
        for c in range(0, len(fol), per_process):
            grp = fol[c : c + per_process]
            name = f"followers-{grp[0]}-{grp[-1]}"
            kids.append(Child(name, _tvf("agents", path, "--ids", ",".join(map(str, grp)), *timed), log_dir / f"{name}.log"))
    if scenario.graph.leader is not None:
        members = ",".join(members_of(scenario.graph.followers, True))
        kids.append(Child(
            f"leader-{scenario.graph.leader}",
            _tvf("leader", path, *timed, "--await", members, "--start-lead", repr(settings.start_lead),
                 *skew(scenario.graph.leader)),
            log_dir / f"leader-{scenario.graph.leader}.log",
        ))
    return kids


def replace_earlier_run(out: Path) -> None:
    """A new run on ``out`` replaces the recording an earlier run left there (its logs, gains and
    report are rewritten too); said, not silent. Within a run a restarted recorder still writes
    the next part."""
    gone = clear_run(out)
    if gone:
        log.warning("%s: replacing the earlier run recorded there (removed %s)", out, ", ".join(q.name for q in gone))


def run_swarm(
    path: str, out: str, settings: RunSettings, *, rows: dict[int, str] | None = None,
    grace_s: float = 20.0, per_process: int = 1, restarts: int = 0, gains_file: str | None = None,
    skews: dict[int, float] | None = None, launched_ns: int | None = None, cpus: str = "off",
) -> SwarmResult:
    """Run a local swarm to completion. Raises AgentError naming every process that failed.

    launched_ns: wall-clock ns of the command (`command_time_ns()` of `tvf swarm`; default now),
    recorded in the manifest so that the report tells command -> t = 0 (`startup_s`). The children
    are forked from this process (see fork_child); TVF_SWARM_FORK=0 in the environment exec's fresh
    interpreters instead, as before (for comparison).

    restarts: a follower process or the recorder that dies is started again (same arguments) up
    to this many times each; a restarted follower takes its plant over from the run's state
    directory, a restarted recorder writes the next file of the run. 0: a failure stops the swarm."""
    from tvf_mesh.model.checks import require_assumptions

    if launched_ns is None:
        launched_ns = time.time_ns()
    check_settings(settings)
    if settings.duration is None:
        raise AgentError("--duration: expected the swarm's run time in seconds, got none")
    duration = settings.duration
    t0 = time.monotonic()
    sc = load_scenario(path)
    gains = load_gains(sc, gains_file)  # designed here when no --gains file is given
    require_assumptions(sc, gains.K1)
    local_view(sc, gains, sc.graph.followers[0])  # refuses protocols that cannot run networked
    outp = Path(out)
    run_dir = outp.parent
    run_dir.mkdir(parents=True, exist_ok=True)
    replace_earlier_run(outp)
    log_dir = run_dir / f"{outp.stem}.logs"
    log_dir.mkdir(exist_ok=True)
    gains_path = run_dir / f"{outp.stem}.gains.json"
    gains_path.write_text(json.dumps(gains_to_json(gains), indent=1, default=float))
    if settings.state_dir is None:
        state_dir = run_dir / f"{outp.stem}.state"
        shutil.rmtree(state_dir, ignore_errors=True)  # a new run: no plant to take over
        settings = replace(settings, state_dir=str(state_dir))
    warm_compiled(sc, gains, settings)
    if per_process > 1 and rows:
        raise AgentError("--per-process and --row-only: expected one of them, got both")
    if skews and per_process > 1:
        raise AgentError("--skew and --per-process: expected one of them (agents sharing a process share its clock)")
    kids = swarm_children(path, outp, gains_path, settings, sc, log_dir, rows, per_process, skews)
    kids[0].argv += ["--launched-ns", str(launched_ns)]  # the recorder: into the manifest
    if cpus == "spread":  # one CPU per process, in start order (a restarted one keeps its CPU)
        placed = spread_cpus(len(kids))
        if not placed:
            raise AgentError("--cpus spread: expected a platform with CPU affinity (sched_setaffinity), got none")
        for k, cpu in zip(kids, placed, strict=True):
            k.argv += ["--cpu", str(cpu)]
    elif cpus != "off":
        raise AgentError(f"--cpus: expected off or spread, got {cpus!r}")
    fork = os.environ.get("TVF_SWARM_FORK", "1") != "0"
    threads = len(os.listdir("/proc/self/task"))
    if fork and threads > 1:  # e.g. `tvf experiment` after a simulation or a Zenoh session in-process
        log.info("swarm: this process runs %d threads; exec'ing the children instead of forking them", threads)
        fork = False
    for k in kids:
        k.fork = fork
    if fork:
        for f in {path, *(rows or {}).values()}:
            load_scenario(f)  # parsed once here: every child's load is then a lookup (topology._LOADED)
        gc.freeze()  # the children's collections never touch (so never copy) the launcher's objects
    stopping = False

    def forward(sig: int, _frm: object) -> None:
        # agents first: their final statistics must still reach the recorder, stopped after them
        nonlocal stopping
        stopping = True
        for k in kids:
            if k.name != "recorder" and k.proc is not None and k.proc.poll() is None:
                k.proc.send_signal(signal.SIGINT)

    old = {s: signal.signal(s, forward) for s in (signal.SIGINT, signal.SIGTERM)}
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    try:
        for k in kids:  # all at once: the leader awaits every member's token (the recorder's too)
            k.start(env)
        agents = [k for k in kids if k.name != "recorder"]
        deadline = time.monotonic() + settings.wait + settings.start_lead + duration + grace_s
        while not stopping and time.monotonic() < deadline:
            if all(k.proc is not None and k.proc.poll() is not None for k in agents):
                break
            failed = [k for k in kids if k.proc is not None and k.proc.poll() not in (None, 0)]
            if any(len(k.exits) >= restarts or k.name.startswith("leader") for k in failed):
                break  # one failed for good (the recorder included): stop the rest
            for k in failed:
                assert k.proc is not None
                code = k.proc.returncode
                assert code is not None
                k.exits.append(code)
                log.warning("%s exited %s; restarting it (%d of %d)", k.name, code, len(k.exits), restarts)
                k.start(env)
            time.sleep(0.1)
        for k in agents:
            if k.proc is not None and k.proc.poll() is None:
                k.proc.send_signal(signal.SIGINT)
        end = time.monotonic() + 15.0
        while time.monotonic() < end and any(k.proc is not None and k.proc.poll() is None for k in agents):
            time.sleep(0.05)
        time.sleep(0.5)  # last messages in flight reach the recorder
        stop_children(kids)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        for k in kids:
            if k.proc is not None and k.proc.poll() is None:
                k.proc.kill()
    res = SwarmResult(outp, run_dir, {k.name: k.code for k in kids}, time.monotonic() - t0,
                      {k.name: str(k.log_path) for k in kids}, stopping, {k.name: k.exits for k in kids if k.exits})
    if not stopping and any(c != 0 for c in res.codes.values()):
        raise AgentError("swarm: expected every process to exit 0, got " + failure_tails(kids))
    return res


def stop_children(kids: list[Child], timeout_s: float = 15.0) -> None:
    """SIGINT every child still running, then wait for each (killed after timeout_s); sets .code."""
    for k in kids:
        if k.proc is not None and k.proc.poll() is None:
            k.proc.send_signal(signal.SIGINT)
    for k in kids:
        if k.proc is None:
            continue
        try:
            k.code = k.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            k.proc.kill()
            k.code = k.proc.wait()
            log.error("%s did not stop within %g s of SIGINT; killed", k.name, timeout_s)


def failure_tails(kids: list[Child]) -> str:
    """`name (exit c): last log lines` of every child that did not exit 0 (swarm and lab errors)."""
    tails = []
    for k in kids:
        if k.code != 0:
            try:
                lines = k.log_path.read_text(errors="replace").strip().splitlines()[-3:]
            except OSError:
                lines = []
            tails.append(f"{k.name} (exit {k.code}): " + " | ".join(lines))
    return "; ".join(tails)


__all__ = ["SwarmResult", "cmd_agent", "cmd_agents", "cmd_leader", "cmd_record", "load_gains", "run_swarm", "swarm_children"]
