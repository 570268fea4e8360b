"""``ralpmr reprocess`` as a user runs it: wall time, Prefect servers started, ports, what outlives it.

Runs ``RALPMR reprocess CASE --workers N`` for this checkout and a baseline executable (e.g. main's
``.venv/bin/ralpmr``) alternately, round after round, so that both see the same machine load.  Each
run is watched through ``/proc``: every process it starts (a Prefect server is ``prefect server
start`` or Prefect's temporary ``uvicorn``), whether anything listened on Dask's dashboard port 8787,
and which of its processes are still alive 2 s after it exits.  The capture folders a run writes
(``<id>.re-<timestamp>``) are removed after it, so every run re-runs the same captures.

    .venv/bin/python benchmarks/reprocess.py --case /tmp/c/case --baseline ../ralpmr-main/.venv/bin/ralpmr \\
        --workers 1 2 --rounds 3 [--api-url]

``--api-url`` also times both with ``PREFECT_API_URL`` set to a server the benchmark starts (and stops).
Without ``--case`` it makes one: ``cases/demo`` copied to a temporary folder and captured 3 times (needs
``make demo``); without ``--baseline`` only this checkout runs, and the baseline is those 3 captures
run one after another by ``ralpmr capture`` (what ``make bench`` prints).
"""

from __future__ import annotations

import argparse
import os
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
OURS = REPO / ".venv" / "bin" / "ralpmr"
DASHBOARD_PORT = 8787


@dataclass
class Run:
    label: str
    workers: int
    wall_s: float
    rc: int
    servers: int
    dashboard_8787: bool
    left_alive: list[str] = field(default_factory=list)


def _processes() -> dict[int, tuple[int, str]]:
    out = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            cmd = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()
        except OSError:
            continue
        if stat[0] != "Z":
            out[int(entry.name)] = (int(stat[1]), cmd)
    return out


def _descendants(root: int, known: dict[int, str]) -> None:
    procs = _processes()
    grew = True
    while grew:
        grew = False
        for pid, (ppid, cmd) in procs.items():
            if pid not in known and (ppid == root or ppid in known):
                known[pid] = cmd
                grew = True


def _port_busy(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(0.2)
        return s.connect_ex(("127.0.0.1", port)) == 0


def _remove_reruns(case: Path, before: set[str]) -> None:
    for cap in (case / "captures").iterdir():
        if cap.name not in before:
            shutil.rmtree(cap, ignore_errors=True)


def run_once(label: str, exe: str, case: Path, workers: int, env: dict) -> Run:
    """One ``reprocess`` of *case*, watched every 0.1 s."""
    before = {p.name for p in (case / "captures").iterdir()}
    busy_before = _port_busy(DASHBOARD_PORT)
    cmd = [exe, "reprocess", str(case), "--workers", str(workers)]
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
    started: dict[int, str] = {}
    dashboard = False
    while proc.poll() is None:
        _descendants(proc.pid, started)
        dashboard = dashboard or (not busy_before and _port_busy(DASHBOARD_PORT))
        time.sleep(0.1)
    wall = time.monotonic() - t0
    out = proc.stdout.read().decode(errors="replace") if proc.stdout else ""
    if proc.returncode != 0:
        print(f"  {label}: rc {proc.returncode}: {out[-600:]}", file=sys.stderr)
    time.sleep(2.0)
    alive = _processes()
    left = [cmd[:90] for pid, cmd in started.items() if pid in alive]
    servers = sum("prefect server start" in c or "uvicorn" in c for c in started.values())
    _remove_reruns(case, before)
    return Run(label, workers, wall, proc.returncode, servers, dashboard, left)


def start_own_server(home: Path):
    """A Prefect server for ``PREFECT_API_URL`` runs (ralpmr's own server helper)."""
    from ralpmr.orchestration import free_port, start_server

    return start_server(free_port(), home=home)


def summarise(runs: list[Run]) -> None:
    print("\nlabel                        workers  wall s (each)                 median  servers  8787  left alive")
    keys = sorted({(r.label, r.workers) for r in runs}, key=lambda k: (k[1], k[0]))
    medians = {}
    for label, workers in keys:
        rs = [r for r in runs if (r.label, r.workers) == (label, workers)]
        walls = [r.wall_s for r in rs]
        medians[label, workers] = statistics.median(walls)
        each = " ".join(f"{w:.1f}" for w in walls)
        left = sum(len(r.left_alive) for r in rs)
        print(
            f"{label:28s} {workers:7d}  {each:28s} {medians[label, workers]:7.1f}  "
            f"{max(r.servers for r in rs):7d}  {'yes' if any(r.dashboard_8787 for r in rs) else 'no':4s}  {left}"
        )
    for (label, workers), med in medians.items():
        base_label = label.replace("ours", "baseline")
        if not label.startswith("ours") or (base_label, workers) not in medians:
            continue
        ours = [r.wall_s for r in runs if (r.label, r.workers) == (label, workers)]
        base = [r.wall_s for r in runs if (r.label, r.workers) == (base_label, workers)]
        pairs = [o / b for o, b in zip(ours, base, strict=False)]  # run back to back in the same round
        print(
            f"{label} / {base_label}, {workers} worker(s): per round {' '.join(f'{p:.2f}' for p in pairs)}, "
            f"median {statistics.median(pairs):.2f}; medians {med:.1f} / {medians[base_label, workers]:.1f} s"
        )


def make_case(exe: str, out: Path, captures: int = 3) -> float:
    """``cases/demo`` copied under *out* without captures, then *captures* ``ralpmr capture`` runs: their seconds."""
    demo = REPO / "cases" / "demo"
    if not (demo / "preop" / "preop.json").is_file():
        raise SystemExit(f"reprocess benchmark: {demo} has no pre-op; run `make demo` or pass --case")
    case = out / "demo"
    shutil.copytree(demo, case, ignore=lambda d, names: ["captures"] if Path(d) == demo else [])
    total = 0.0
    for _ in range(captures):
        t0 = time.monotonic()
        pair = ["--left", str(case / "intraop" / "left.png"), "--right", str(case / "intraop" / "right.png")]
        subprocess.run([exe, "capture", str(case), *pair], check=True, stdout=subprocess.DEVNULL)
        total += time.monotonic() - t0
    return total


def _parse(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--case", type=Path, help="a case folder with complete captures (default: 3 of cases/demo)")
    ap.add_argument("--baseline", help="the ralpmr executable to compare with (default: none, only this checkout)")
    ap.add_argument("--ours", default=str(OURS), help="this checkout's ralpmr (default: %(default)s)")
    ap.add_argument("--workers", type=int, nargs="+", default=[2], help="worker counts (default: 2)")
    ap.add_argument("--rounds", type=int, default=3, help="alternating rounds (default: 3)")
    ap.add_argument("--api-url", action="store_true", help="also time both with PREFECT_API_URL set")
    ap.add_argument("--prefect-home", type=Path, help="PREFECT_HOME for every run (default: a temporary one)")
    return ap.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = _parse(argv)
    scratch = Path(tempfile.mkdtemp(prefix="reprocess-bench-"))
    home = args.prefect_home or scratch / "prefect"
    env = {k: v for k, v in os.environ.items() if k != "PREFECT_API_URL"}
    env.update(PREFECT_HOME=str(home), PREFECT_SERVER_ANALYTICS_ENABLED="false")
    capture_s = None
    if args.case is None:
        capture_s = make_case(args.ours, scratch)
        args.case = scratch / "demo"
        print(f"made {args.case}: 3 x `ralpmr capture` in {capture_s:.2f} s (the baseline without --baseline)")
    modes = [("", env)]
    server = None
    if args.api_url:
        server = start_own_server(home)
        modes.append((" +API_URL", dict(env, PREFECT_API_URL=server.api_url)))
    pair = [("baseline", args.baseline), ("ours", args.ours)] if args.baseline else [("ours", args.ours)]
    runs: list[Run] = []
    try:
        run_once("warm-up (ours)", args.ours, args.case, 1, env)  # first use of PREFECT_HOME migrates its database
        for rnd in range(args.rounds):
            for workers in args.workers:
                for suffix, mode_env in modes:
                    for label, exe in pair if rnd % 2 == 0 else pair[::-1]:
                        r = run_once(label + suffix, exe, args.case, workers, mode_env)
                        load = os.getloadavg()[0]
                        print(
                            f"round {rnd + 1} {r.label:20s} workers {workers}: {r.wall_s:6.2f} s  load {load:.1f}",
                            flush=True,
                        )
                        runs.append(r)
    finally:
        if server is not None:
            server.stop()
        if args.case == scratch / "demo":
            shutil.rmtree(scratch, ignore_errors=True)
    summarise(runs)
    if capture_s:
        for r in runs:
            if r.label == "ours":
                print(f"ours, {r.workers} worker(s): {r.wall_s:.1f} s = {r.wall_s / capture_s:.2f} x the 3 captures")
    return 0


if __name__ == "__main__":
    sys.exit(main())
